"""The MAVLink link itself: one identity, MAVLink 2 whatever imported pymavlink first, an
exclusive serial port, a dead port reported, an I/O thread that fails safe, and malformed
traffic counted without stalling the override stream. Real bytes over real sockets and ptys.
"""

import itertools
import os
import random
import socket
import subprocess
import sys
import time

import pytest

from lerobot_cil.truck import safety
from lerobot_cil.truck.config_traxxas import TraxxasRobotConfig
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig
from lerobot_cil.truck.fake_autopilot import FakeRover
from lerobot_cil.truck.mavlink_link import LinkIdentityError, MavlinkLink, import_mavutil
from lerobot_cil.truck.testing import SerialBridge, drive_until, wait_until
from lerobot_cil.truck.traxxas import LinkFault, TraxxasRobot
from lerobot_cil.truck.traxxas_rc import TraxxasRC

RADIO = {1: 1500, 2: 1500, 3: 1500, 4: 1500, 5: 1000, 6: 1000, 7: 2000, 8: 1800}
DRIVE = {"steering.pos": 0.5, "throttle.pos": 0.3}


@pytest.fixture
def rover():
    with FakeRover(params={"RC_OVERRIDE_TIME": 60}, radio=RADIO, heartbeat_s=0.2) as r:
        yield r


def robot_on(url: str, **overrides) -> TraxxasRobot:
    cfg = dict(mavlink_url=url, cameras={}, connect_timeout_s=3.0, watchdog_s=1.0, safe_neutral_s=0.1)
    return TraxxasRobot(TraxxasRobotConfig(**{**cfg, **overrides}))


def drive_for(robot: TraxxasRobot, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        robot.send_action(DRIVE)
        time.sleep(0.02)


def first_link_fault(robot: TraxxasRobot, timeout_s: float) -> LinkFault:
    """Drive at 50 Hz until send_action raises LinkFault (which is returned), at most `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            robot.send_action(DRIVE)
        except LinkFault as e:
            return e
        time.sleep(0.02)
    raise AssertionError(f"no LinkFault within {timeout_s} s")


def test_mavlink_2_whoever_imported_pymavlink_first():
    """A process that imported pymavlink without MAVLINK20 gets MAVLink 1 from it; the link's
    frames must be MAVLink 2 anyway (magic 0xFD)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(5.0)
        code = (
            "import os; os.environ.pop('MAVLINK20', None)\n"
            "from pymavlink import mavutil\n"
            "assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == '1.0'\n"
            "from lerobot_cil.truck.mavlink_link import MavlinkLink\n"
            f"link = MavlinkLink('udpout:127.0.0.1:{sink.getsockname()[1]}')\n"
            "try:\n    link.open(1.0)\nexcept TimeoutError:\n    pass\n"
        )
        env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
        proc = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        frame = sink.recv(1024)
    assert frame[0] == 0xFD, f"MAVLink 1 frame (magic {frame[0]:#x}) from the link"


def test_one_link_one_identity_whoever_connects_first(rover):
    url = f"udpout:127.0.0.1:{rover.port}"
    teleop = TraxxasRC(TraxxasRCConfig(mavlink_url=url, connect_timeout_s=3.0))
    teleop.connect()  # lerobot-record connects the teleoperator first, with its defaults
    try:
        robot = robot_on(url, system_id=254)
        with pytest.raises(LinkIdentityError, match=r"system_id: 255 \(already open\) vs 254"):
            robot.connect()
        robot = robot_on(url)
        robot.connect()  # the same identity: one shared link
        assert robot.link is not None and robot.link.teleop_readers == 1
        robot.disconnect()
    finally:
        teleop.disconnect()


def test_the_serial_port_is_opened_exclusively(rover):
    with SerialBridge(rover.port) as bridge:
        robot = robot_on(bridge.path)
        robot.connect()
        try:
            with pytest.raises(ConnectionError, match=f"{bridge.path} is in use"):
                MavlinkLink(bridge.path).open(1.0)  # what a second process opening it meets
            code = (
                "from lerobot_cil.truck.mavlink_link import MavlinkLink\n"
                f"MavlinkLink({bridge.path!r}).open(1.0)\n"
            )
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
            assert proc.returncode != 0 and "is in use by" in proc.stderr, proc.stderr[-2000:]
            drive_for(robot, 0.2)
            assert rover.overridden() == [1, 3]  # the first user was not disturbed
        finally:
            robot.disconnect()


def test_an_unplugged_serial_adapter_is_a_fault_and_an_error(rover):
    with SerialBridge(rover.port) as bridge:
        robot = robot_on(bridge.path, vehicle_timeout_s=2.0)
        robot.connect()
        drive_for(robot, 0.2)
        bridge.unplug()
        t = time.monotonic()
        fault = first_link_fault(robot, 1.0)
        assert time.monotonic() - t < 1.0  # well before the vehicle timeout: the port says so
        assert "MAVLink link dead: every read from" in str(fault)
        with pytest.raises(LinkFault):
            robot.get_observation()
        time.sleep(0.5)
        errors = robot.link.state().rx_errors
        assert errors < 100, f"{errors} receive errors: the I/O thread spins on a dead port"
        robot.disconnect()


def test_an_io_thread_failure_sends_neutral_then_release_and_raises(rover):
    robot = robot_on(f"udpout:127.0.0.1:{rover.port}", safe_neutral_s=0.2)
    robot.connect()
    assert drive_until(robot, lambda: rover.overridden() == [1, 3], DRIVE)

    def broken_tick(now, blocked=None, release_at_once=False):
        raise RuntimeError("a bug in the control tick")

    robot._supervisor.tick = broken_tick  # the next tick fails on the I/O thread
    t = time.perf_counter()
    robot.link.wake()
    assert wait_until(lambda: rover.overridden() == [], 0.2 + 0.5)
    neutral = [r.at for r in rover.received if r.at >= t and r.values[0] == 1500 and r.values[2] == 1500]
    release = [r.at for r in rover.received if r.at >= t and r.values[0] == 0 and r.values[2] == 0]
    assert neutral and release and neutral[0] < release[0]
    assert release[0] - neutral[0] >= 0.2 - 0.03  # neutral was held, then released
    with pytest.raises(LinkFault, match=r"I/O thread failed \(RuntimeError\('a bug in the control tick'\)\)"):
        robot.send_action(DRIVE)
    assert robot.safety_events == [] or robot.safety_events[-1][1] != safety.WATCHDOG
    robot.disconnect()


def _junk_frames(rng: random.Random, mav, count: int) -> tuple[bytes, dict[str, int]]:
    """`count` bad frames of four kinds, each followed by a valid one from the autopilot.

    A frame cut one byte short and followed by another frame's magic byte passes the 16-bit CRC
    1 time in 256: MAVLink's own limit. So the cut frames carry the radio's real values, and
    one that slips through changes nothing (the robot would act on it as on any other)."""
    mavlink = import_mavutil().mavlink
    good = mav.heartbeat_encode(10, 3, 1 | 128, 0, 4).pack(mav)  # as the rover's own: armed, MANUAL
    foreign = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    kinds = dict.fromkeys(("random", "truncated", "bad_crc", "wrong_sysid"), 0)
    radio = [RADIO.get(ch, 0) for ch in range(1, 19)]
    out = bytearray()
    for _ in range(count):
        kind = rng.choice(list(kinds))
        kinds[kind] += 1
        frame = mav.rc_channels_encode(0, 8, *radio, 255).pack(mav)
        if kind == "random":
            out += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
        elif kind == "truncated":
            out += frame[: rng.randint(1, len(frame) - 1)]
        elif kind == "bad_crc":
            out += frame[:-1] + bytes([frame[-1] ^ 0x5A])
        else:
            out += foreign.rc_channels_encode(0, 8, *([2000] * 18), 255).pack(foreign)
        out += good
    return bytes(out), kinds


def test_malformed_traffic_is_counted_and_never_stalls_the_override_stream(rover):
    robot = robot_on(f"udpout:127.0.0.1:{rover.port}", rc_timeout_s=1.0, watchdog_s=1.0)
    robot.connect()
    rng = random.Random(7)
    sent = {"frames": 0}

    def flood(conn) -> None:
        data, kinds = _junk_frames(rng, conn.mav, 50)
        for k, v in kinds.items():
            sent[k] = sent.get(k, 0) + v
        sent["frames"] += 50
        conn.write(data)

    start = time.perf_counter()
    end = time.monotonic() + 4.0
    while time.monotonic() < end and sent["frames"] < 12_000:
        robot.send_action(DRIVE)
        rover.inject(flood)
        rover.inject(flood)
        time.sleep(0.02)
    drive_for(robot, 0.3)
    state = robot.link.state()
    got = [r.at for r in rover.received if r.at >= start]
    gaps = [b - a for a, b in itertools.pairwise(got)]
    print(
        f"\nmalformed traffic: {sent}; link counted {state.bad_messages} malformed and "
        f"{state.foreign_messages} from other systems, {state.messages} valid; "
        f"override stream {len(got)} frames, largest gap {max(gaps) * 1e3:.0f} ms"
    )
    assert sent["frames"] >= 10_000
    assert robot.link.error is None and robot.link.is_open
    # A truncated frame can swallow the one after it, so the counts are close, not exact.
    assert state.foreign_messages >= 0.8 * sent["wrong_sysid"]
    assert state.bad_messages + state.foreign_messages >= 0.9 * sent["frames"]
    assert max(gaps) < 0.25  # the override kept flowing (50 Hz nominal; a generous bound)
    assert rover.overridden() == [1, 3] and robot.disengaged is None and robot.safety_events == []
    assert robot.link.state().rc_channels[1] == 1500  # the foreign RC_CHANNELS were not taken
    robot.disconnect()


def test_udpin_endpoint_where_the_autopilot_sends_first():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with FakeRover(url=f"udpout:127.0.0.1:{port}", radio=RADIO, heartbeat_s=0.2) as rover:
        robot = robot_on(f"udpin:127.0.0.1:{port}")
        robot.connect()
        try:
            assert drive_until(robot, lambda: rover.overridden() == [1, 3], DRIVE)
        finally:
            robot.disconnect()
        assert wait_until(lambda: rover.overridden() == [], 0.5)


def test_the_tick_runs_at_the_owners_deadline_not_a_period_later(rover):
    """A timeout that expires between two ticks is acted on when it expires."""
    link = MavlinkLink(f"udpout:127.0.0.1:{rover.port}", control_rate_hz=2.0)  # ticks 0.5 s apart
    link.open(3.0)
    ticks: list[float] = []
    due = {"at": None}
    try:
        link.set_control(lambda now: ticks.append(now) or None, deadline=lambda: due["at"])
        time.sleep(0.2)
        due["at"] = time.monotonic() + 0.1
        assert wait_until(lambda: any(t >= due["at"] for t in ticks), 1.0)
        first = min(t for t in ticks if t >= due["at"])
        assert first - due["at"] < 0.1  # not at the next 0.5 s tick
    finally:
        link.close()


def test_the_io_thread_asks_for_real_time_priority():
    with FakeRover(radio=RADIO, heartbeat_s=0.2) as rover:
        link = MavlinkLink(f"udpout:127.0.0.1:{rover.port}")
        link.open(3.0)
        try:
            assert link.priority_applied in ("realtime", "high", "normal")
            if os.geteuid() == 0:  # allowed here: the thread itself runs SCHED_RR
                assert link.priority_applied == "realtime"
                assert os.sched_getscheduler(link.io_thread_id) == os.SCHED_RR
        finally:
            link.close()
        with pytest.raises(ValueError, match="io_priority='fast'"):
            MavlinkLink("udpout:127.0.0.1:1", io_priority="fast")


def test_a_link_that_goes_silent_is_a_fault_and_an_error(rover):
    """The wire from the autopilot breaks (it still hears us): no valid message for the vehicle
    timeout. The truck is already safe after rc_timeout_s (RC telemetry lost); then the fault."""
    robot = robot_on(f"udpout:127.0.0.1:{rover.port}", vehicle_timeout_s=1.0)
    robot.connect()
    assert drive_until(robot, lambda: rover.overridden() == [1, 3], DRIVE)
    t = time.monotonic()
    rover.mute = True
    fault = first_link_fault(robot, 1.0 + 0.5)
    assert time.monotonic() - t >= 1.0 - 0.2 - 0.05  # 1 s after the last HEARTBEAT (5 Hz)
    assert "MAVLink link dead: no HEARTBEAT for 1 s and no valid MAVLink message for" in str(fault)
    assert rover.overridden() == []  # released long before: RC telemetry lost after 0.5 s
    robot.disconnect()
