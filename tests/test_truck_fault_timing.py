"""The fault-timing script runs and reports every fault it is asked for (figures: docs/truck.md;
no timing is asserted here: a benchmark prints, it does not pass or fail)."""

from lerobot_cil.truck import fault_timing


def test_the_fault_timing_script_measures_and_prints(capsys):
    assert (
        fault_timing.main(["--load=0", "--repeats=1", "--faults=nan,io_thread", "--io_priority=normal"]) == 0
    )
    out = capsys.readouterr().out
    rows = [line.split()[0] for line in out.splitlines()[2:] if line.strip()]
    assert rows == ["nan", "io_thread"], out
