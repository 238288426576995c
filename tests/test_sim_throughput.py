"""`lerobot-cil sim-throughput` at a tiny size: every figure it prints is measured and sane."""

import time

import pytest

from lerobot_cil.sim import throughput


def test_timed_adds_up_the_time_of_each_call():
    spent = [0.0]
    call = throughput._timed(lambda: time.sleep(0.02), spent)
    started = time.perf_counter()
    call()
    time.sleep(0.05)  # not inside a call: not counted
    call()
    wall = time.perf_counter() - started
    # Bounded by the wall time less the pause between the calls, not by a fixed figure: a loaded
    # machine (a CI run once stalled this process 2.5 s) must not fail it.
    assert 0.04 <= spent[0] <= wall - 0.05


def test_sim_throughput_reports_rates_and_the_rendering_share(capsys):
    figures = throughput.measure("town1", steps=12, vehicles=2, pedestrians=2)
    for n in (1, 3):
        share = figures[f"step {n} cam, rendering share"]
        assert 0.0 < share < 1.0  # zero would mean the steps' render call was never timed
        assert figures[f"step {n} cam, bound"] == pytest.approx(figures[f"step {n} cam"] / share)
    # Three cameras draw three times the pixels for the same simulation.
    assert figures["step 3 cam, rendering share"] > figures["step 1 cam, rendering share"]
    assert all(value > 0 for value in figures.values())
    assert throughput.main(["--steps=6", "--vehicles=1", "--pedestrians=1"]) == 0
    out = capsys.readouterr().out
    assert "rendering share" in out and "steps/s at most, were the rest free" in out


def test_sim_throughput_refuses_an_unknown_town(capsys):
    with pytest.raises(SystemExit) as exit_:
        throughput.main(["--town=town9"])
    assert exit_.value.code == 2
    assert "unknown --town=town9" in capsys.readouterr().err
