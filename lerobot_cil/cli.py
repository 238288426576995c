"""`lerobot-cil <subcommand> [--key=value ...]`: the project's tools in one console script.

Each subcommand lives in its own module and is imported only when asked for, so that
`lerobot-cil --help` stays fast and hardware libraries load only where they are used.
"""

import importlib
import sys

# subcommand -> (module with a `main(argv) -> int`, one-line description)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "lerobot_cil.experiments.demo",
        "the main job: collect in the simulator, train with lerobot-train, benchmark",
    ),
    "demo-commands": (
        "lerobot_cil.experiments.demo_commands",
        "command following in minutes on generated frames, against a non-conditional model",
    ),
    "throughput": (
        "lerobot_cil.benchmarks.throughput",
        "measure training samples/s, inference latency, data loading",
    ),
    "export": (
        "lerobot_cil.deploy.export",
        "a trained policy as an ONNX model for onnxruntime, parity-checked against torch",
    ),
    "latency": (
        "lerobot_cil.benchmarks.latency",
        "camera-to-override latency of lerobot-rollout on the fake truck, torch vs onnxruntime",
    ),
    "convert-corl2017": (
        "lerobot_cil.convert.corl2017",
        "convert the CARLA CoRL2017 HDF5 files into a CIL dataset",
    ),
    "convert-carla100": (
        "lerobot_cil.convert.carla100",
        "convert CARLA100 / COiLTRAiNE episodes into a CIL dataset",
    ),
    "collect": (
        "lerobot_cil.sim.collect",
        "record the scripted expert in the cil_town simulator as a LeRobot dataset",
    ),
    "dagger": (
        "lerobot_cil.sim.dagger",
        "a policy drives in cil_town, the expert takes over off the lane: corrections as a dataset",
    ),
    "dagger-round": (
        "lerobot_cil.experiments.dagger_round",
        "one DAgger round: benchmark, corrections, aggregate, lerobot-train --policy.path, benchmark",
    ),
    "benchmark": (
        "lerobot_cil.sim.benchmark",
        "CoRL2017-style driving benchmark in cil_town (a policy or --expert)",
    ),
    "reproduce": (
        "lerobot_cil.experiments.reproduce",
        "the paper's Table 1: collect, train every row with lerobot-train, benchmark, report",
    ),
    "sim-throughput": (
        "lerobot_cil.sim.throughput",
        "measure the simulator's steps/s (render, physics, expert)",
    ),
    "drive-report": (
        "lerobot_cil.experiments.drive_report",
        "the paper's truck report of a recorded drive: time, distance, interventions, missed turns",
    ),
    "town-mission": (
        "lerobot_cil.sim.mission",
        "a cil_town route as an autopilot mission file (QGC WPL 110), to try a policy on it in the simulator and on the truck",
    ),
    "fake-autopilot": (
        "lerobot_cil.truck.fake_autopilot",
        "a simulated ArduPilot Rover on MAVLink/UDP, for the truck without a truck",
    ),
    "frame-server": (
        "lerobot_cil.truck.frame_server",
        "serve video files or a test pattern as LeRobot zmq cameras",
    ),
    "truck-corrections": (
        "lerobot_cil.truck.corrections",
        "a truck rollout as training data: the driver's sticks as action on takeover frames",
    ),
    "repair-dataset": (
        "lerobot_cil.recording.repair",
        "a LeRobot dataset left by a crash, back to its longest verified prefix of complete episodes",
    ),
    "power-cut-test": (
        "lerobot_cil.recording.power_cut",
        "SIGKILL a real recording at random moments; count the saved episodes that survive",
    ),
    "truck-check": (
        "lerobot_cil.truck.preflight",
        "the truck's preflight check with the robot's flags: PASS/FAIL per check, with the fix",
    ),
}


def bool_flag(value: str) -> bool:
    """`--flag`, `--flag=true` and `--flag=false` alike, as in LeRobot's own CLIs."""
    lowered = value.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {value!r}")


def add_bool_flag(parser, name: str, help: str) -> None:
    parser.add_argument(name, type=bool_flag, nargs="?", const=True, default=False, help=help)


def usage() -> str:
    lines = ["usage: lerobot-cil <subcommand> [--key=value ...]", "", "subcommands:"]
    lines += [f"  {name:<12} {description}" for name, (_, description) in SUBCOMMANDS.items()]
    lines += ["", "Run `lerobot-cil <subcommand> --help` for its options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"lerobot-cil: unknown subcommand '{name}'\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
