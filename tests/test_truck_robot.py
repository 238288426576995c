"""`TraxxasRobot` and `TraxxasRC` against the simulated autopilot, over real MAVLink on loopback UDP.

Safety bounds are the feature: each fault must end in neutral, then released overrides, within
its configured time plus 0.5 s.
"""

import math
import statistics
import threading
import time

import pytest

from lerobot_cil.noise import TriangularNoiseConfig
from lerobot_cil.truck import safety
from lerobot_cil.truck.config_traxxas import TraxxasRobotConfig
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig
from lerobot_cil.truck.fake_autopilot import FakeRover
from lerobot_cil.truck.frame_server import FrameServer, pattern_source
from lerobot_cil.truck.mavlink_link import MavlinkURLError
from lerobot_cil.truck.testing import wait_until, zmq_cameras
from lerobot_cil.truck.traxxas import NOISE_COLUMN, TAKEOVER_COLUMN, CameraFault, TraxxasRobot
from lerobot_cil.truck.traxxas_rc import TraxxasRC

DRIVE = {"steering.pos": 0.5, "throttle.pos": 0.3}  # -> 1750 µs, 1650 µs
SLACK_S = 0.5


@pytest.fixture
def rover():
    # RC_OVERRIDE_TIME -1: overrides never expire, so a released channel was released by us.
    radio = {1: 1500, 2: 1500, 3: 1500, 4: 1500, 5: 1000, 6: 1000}
    with FakeRover(params={"RC_OVERRIDE_TIME": -1}, radio=radio, heartbeat_s=0.2) as r:
        yield r


def make_robot(rover: FakeRover, **overrides) -> TraxxasRobot:
    cfg = dict(
        mavlink_url=f"udpout:127.0.0.1:{rover.port}",
        cameras={},
        connect_timeout_s=3.0,
        watchdog_s=0.3,
        safe_neutral_s=0.1,
        vehicle_timeout_s=0.6,
    )
    cfg.update(overrides)
    return TraxxasRobot(TraxxasRobotConfig(**cfg))


@pytest.fixture
def robot(rover):
    r = make_robot(rover)
    r.connect()
    yield r
    if r.is_connected:
        r.disconnect()


def drive_for(robot: TraxxasRobot, seconds: float, action=DRIVE) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        robot.send_action(action)
        time.sleep(0.02)


def released(rover: FakeRover) -> bool:
    return rover.overridden() == []


def saw_neutral_after(rover: FakeRover, t: float) -> bool:
    return any(r.at >= t and r.values[0] == 1500 and r.values[2] == 1500 for r in rover.received)


def test_override_bytes_seen_by_the_autopilot(rover, robot):
    drive_for(robot, 0.3)
    last = rover.received[-1]
    assert last.sysid == 255
    assert last.values[:8] == [1750, 65535, 1650, 65535, 65535, 65535, 65535, 65535]
    assert last.values[8:] == [0] * 10  # "ignore" on 9-18
    assert rover.overridden() == [1, 3] and rover.servo_outputs()[:3] == [1750, 0, 1650]
    # Re-sent at the control rate while the action is held (no new send_action for 0.2 s).
    before = len(rover.received)
    robot.send_action(DRIVE)
    time.sleep(0.2)
    assert len(rover.received) - before >= 4  # 50 Hz nominal; generous for a loaded machine


def test_throttle_limit_and_action_returned(rover, robot):
    sent = robot.send_action({"steering.pos": -2.0, "throttle.pos": 1.0})
    assert sent == {"steering.pos": -1.0, "throttle.pos": 0.5}
    assert wait_until(lambda: rover.rc_in()[:3] == [1000, 1500, 1750], 1.0)
    # lerobot-rollout's return-to-initial-position sends the observation's `.pos` keys: neutral.
    sent = robot.send_action({"command.pos": 1.0, "steering_noise.pos": 0.0, "takeover.pos": 0.0})
    assert sent == {"steering.pos": 0.0, "throttle.pos": 0.0}
    assert wait_until(lambda: rover.rc_in()[:3] == [1500, 1500, 1500], 1.0)


def test_control_loop_latency(rover, robot):
    """Action in -> override bytes received by the autopilot, on loopback; printed for the note."""
    latencies = []
    for i in range(100):
        value = 0.01 * (i % 50)
        expected = round(1500 + value * 500)
        t0 = time.perf_counter()
        robot.send_action({"steering.pos": value, "throttle.pos": 0.0})
        ok = wait_until(
            lambda e=expected, t=t0: any(r.at >= t and r.values[0] == e for r in rover.received[-5:]),
            0.5,
            0.0005,
        )
        assert ok
        hit = next(r for r in reversed(rover.received) if r.values[0] == expected)
        latencies.append((hit.at - t0) * 1e3)
        time.sleep(0.005)
    latencies.sort()
    median, p95 = statistics.median(latencies), latencies[94]
    print(
        f"\ncontrol-loop latency (send_action -> RC_CHANNELS_OVERRIDE received): median {median:.2f} ms, p95 {p95:.2f} ms, max {latencies[-1]:.2f} ms"
    )
    assert median < 100.0  # a safety bound, not a benchmark


def test_watchdog_goes_neutral_then_releases(rover, robot):
    drive_for(robot, 0.2)
    stopped = time.perf_counter()
    assert wait_until(
        lambda: released(rover), robot.config.watchdog_s + robot.config.safe_neutral_s + SLACK_S
    )
    assert saw_neutral_after(rover, stopped)
    assert robot.safety_events[-1][1] == safety.WATCHDOG
    drive_for(robot, 0.1)  # a new action drives again
    assert rover.overridden() == [1, 3]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "fast", None])
def test_non_finite_action_is_refused_and_makes_safe(rover, robot, bad):
    drive_for(robot, 0.1)
    t = time.perf_counter()
    sent = robot.send_action({"steering.pos": bad, "throttle.pos": 0.2})
    assert sent == {"steering.pos": 0.0, "throttle.pos": 0.0}
    assert wait_until(lambda: released(rover), robot.config.safe_neutral_s + SLACK_S)
    assert saw_neutral_after(rover, t)
    assert robot.safety_events[-1][1] == safety.NON_FINITE
    robot.send_action(DRIVE)
    assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)


def test_vehicle_heartbeat_loss_releases(rover, robot):
    stop = threading.Event()
    driver = threading.Thread(
        target=lambda: [robot.send_action(DRIVE) or time.sleep(0.02) for _ in iter(stop.is_set, True)]
    )
    driver.start()
    try:
        assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
        rover.send_heartbeat = False
        assert wait_until(
            lambda: released(rover),
            robot.config.vehicle_timeout_s + 0.2 + robot.config.safe_neutral_s + SLACK_S,
        )
        assert robot.safety_events[-1][1] == safety.VEHICLE_LOST
        rover.send_heartbeat = True  # it comes back: the fresh actions drive again
        assert wait_until(lambda: rover.overridden() == [1, 3], 2.0)
    finally:
        stop.set()
        driver.join(2.0)


def test_disconnect_always_releases(rover, robot):
    drive_for(robot, 0.1)
    assert rover.overridden() == [1, 3]
    robot.disconnect()
    assert wait_until(lambda: released(rover), SLACK_S)
    assert not robot.is_connected


def test_camera_loss_makes_safe_and_raises(rover):
    pytest.importorskip(
        "zmq", reason="pyzmq (LeRobot's zmq cameras) is a dependency of lerobot_policy_cil: pip install -e ."
    )
    with FrameServer(0, {"center": pattern_source(200, 88)}, fps=30) as frames:
        robot = make_robot(rover, cameras=zmq_cameras(frames.port, names=("center",)), camera_max_age_ms=300)
        robot.connect()
        stop = threading.Event()
        driver = threading.Thread(
            target=lambda: [robot.send_action(DRIVE) or time.sleep(0.02) for _ in iter(stop.is_set, True)]
        )
        driver.start()  # actions keep coming: the watchdog stays quiet, the camera is the fault
        try:
            obs = robot.get_observation()
            assert obs["center"].shape == (88, 200, 3) and obs["center"].dtype.name == "uint8"
            assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
            frames.stop()  # the camera goes silent
            fault: list[Exception] = []

            def observe() -> bool:
                try:
                    robot.get_observation()
                except CameraFault as e:
                    fault.append(e)
                    return True
                return False

            assert wait_until(observe, 0.3 + SLACK_S, 0.02)
            t = time.perf_counter()
            assert "camera 'center' stopped delivering" in str(fault[0])
            assert wait_until(
                lambda: (ev := robot.safety_events) and ev[-1][1].startswith(safety.CAMERA_LOST), SLACK_S
            )
            assert wait_until(lambda: released(rover), robot.config.safe_neutral_s + SLACK_S)
            assert any(r.values[:3] == [1500, 65535, 1500] for r in rover.received if r.at >= t - 0.1)
            time.sleep(0.1)
            assert released(rover)  # latched: the actions still coming do not drive a blind truck
        finally:
            stop.set()
            driver.join(2.0)
            robot.disconnect()


def test_driver_takeover_disengages_and_is_reported(rover):
    robot = make_robot(rover, takeover_hold_s=0.05, reengage_after_s=0.3, watchdog_s=1.0)
    robot.connect()
    stop = threading.Event()
    driver = threading.Thread(
        target=lambda: [robot.send_action(DRIVE) or time.sleep(0.02) for _ in iter(stop.is_set, True)]
    )
    driver.start()
    try:
        assert wait_until(lambda: rover.overridden() == [1, 3], 1.0)
        rover.set_radio(2, 1900)  # the driver steers hard right: the stick copy moves
        assert wait_until(lambda: released(rover), 0.2 + 0.05 + SLACK_S)
        assert robot.interventions == 1
        assert robot.get_observation()[TAKEOVER_COLUMN] == 1.0
        assert robot.safety_events[-1][1] == safety.TAKEOVER
        rover.set_radio(1, 1900)  # with the channel released, the driver's own stick steers
        assert wait_until(lambda: rover.servo_outputs()[0] == 1900, 1.0)
        rover.set_radio(2, 1500)
        rover.set_radio(1, 1500)
        assert wait_until(lambda: rover.overridden() == [1, 3], 0.3 + SLACK_S + 0.2)  # re-engaged
        assert robot.get_observation()[TAKEOVER_COLUMN] == 0.0 and robot.interventions == 1
    finally:
        stop.set()
        driver.join(2.0)
        robot.disconnect()


def test_rc_teleop_reads_the_sticks_while_the_robot_overrides(rover):
    url = f"udpout:127.0.0.1:{rover.port}"
    teleop = TraxxasRC(TraxxasRCConfig(mavlink_url=url, connect_timeout_s=3.0))
    teleop.connect()  # lerobot-record connects the teleop first: the two share one link
    robot = make_robot(rover)
    robot.connect()
    try:
        assert robot.link is not None and robot.link.teleop_readers == 1
        rover.set_radio(2, 1800)
        rover.set_radio(4, 1250)
        rover.set_radio(1, 1800)
        assert wait_until(lambda: teleop.get_action() == {"steering.pos": 0.6, "throttle.pos": -0.5}, 2.0)
        drive_for(robot, 0.3, {"steering.pos": -0.4, "throttle.pos": 0.1})
        # ch1 shows the override (ArduPilot reports it), the teleop still sees the stick on ch2.
        assert rover.rc_in()[0] == 1300
        assert teleop.get_action()["steering.pos"] == pytest.approx(0.6)
        assert robot.interventions == 0 and rover.overridden() == [1, 3]  # no takeover while recording
    finally:
        robot.disconnect()
        teleop.disconnect()
    assert wait_until(lambda: released(rover), SLACK_S)


def test_noise_is_added_to_what_the_truck_gets_and_labelled_per_frame(rover):
    robot = make_robot(
        rover, noise=TriangularNoiseConfig(fraction=0.5, min_duration_s=0.1, max_duration_s=0.3), noise_seed=3
    )
    robot.connect()
    try:
        noisy = 0
        for _ in range(60):
            obs = robot.get_observation()
            noise = obs[NOISE_COLUMN]
            sent = robot.send_action({"steering.pos": 0.1, "throttle.pos": 0.0})
            assert sent["steering.pos"] == pytest.approx(max(-1.0, min(1.0, 0.1 + noise)))
            pulse = robot.config.steering_pwm.to_pwm(sent["steering.pos"])
            assert wait_until(
                lambda p=pulse: rover.received and rover.received[-1].values[0] == p, 0.5, 0.001
            )
            noisy += abs(noise) > 1e-6
            time.sleep(0.02)
        assert noisy >= 5
    finally:
        robot.disconnect()


def test_noise_config_is_checked():
    with pytest.raises(ValueError, match="noise fraction"):
        TraxxasRobotConfig(cameras={}, noise=TriangularNoiseConfig(fraction=1.5))


def test_malformed_and_foreign_traffic_does_not_crash_the_robot(rover, robot):
    drive_for(robot, 0.1)
    rover.inject(lambda conn: conn.write(b"\xfe\x05\x00\x00\x00garbage\xfd\xff" * 50))

    # Another system on the bus: its heartbeat and RC_CHANNELS must not be taken for the autopilot's.
    def foreign(conn):
        mav = conn.mav
        src = mav.srcSystem
        mav.srcSystem = 42
        mav.rc_channels_send(0, 8, *([2000] * 18), 255)
        mav.heartbeat_send(10, 3, 0, 4, 4)
        mav.srcSystem = src

    rover.inject(foreign)
    drive_for(robot, 0.3)
    state = robot.link.state()
    assert robot.link.is_open and robot.link.error is None
    assert state.bad_messages > 0
    assert state.custom_mode == 0 and state.rc_channels[1] == 1500  # ignored the foreign system
    assert rover.overridden() == [1, 3]
    assert robot.get_observation()["command.pos"] == 1.0  # switch low -> left


def test_observation_speed_and_command(rover, robot):
    beats = rover.gcs_heartbeats
    drive_for(robot, 1.1, {"steering.pos": 0.0, "throttle.pos": 0.25})
    assert rover.gcs_heartbeats - beats >= 2  # HEARTBEAT at 2 Hz keeps the GCS failsafe quiet
    obs = robot.get_observation()
    assert obs["speed.vel"] > 0.5  # VFR_HUD groundspeed of the simulated truck
    rover.set_radio(5, 2000)
    assert wait_until(lambda: robot.get_observation()["command.pos"] == 3.0, 1.0)  # high -> right
    rover.set_radio(6, 2000)
    assert wait_until(lambda: robot.get_observation()["command.pos"] == 0.0, 1.0)  # follow switch


def test_clear_errors_for_bad_endpoints_and_missing_cameras(rover):
    with pytest.raises(FileNotFoundError, match="/dev/ttyNOPE does not exist"):
        TraxxasRobot(TraxxasRobotConfig(mavlink_url="/dev/ttyNOPE", cameras={})).connect()
    with pytest.raises(MavlinkURLError, match="unrecognised MAVLink URL"):
        TraxxasRobot(TraxxasRobotConfig(mavlink_url="mavlink://truck", cameras={})).connect()
    with pytest.raises(ConnectionError, match="cannot open MAVLink endpoint /dev/null"):
        TraxxasRobot(TraxxasRobotConfig(mavlink_url="/dev/null", cameras={})).connect()  # not a serial port
    # Nothing answers on this port: no heartbeat, a timeout that says what to check.
    with FakeRover() as silent:
        port = silent.port
    with pytest.raises(TimeoutError, match="no HEARTBEAT"):
        TraxxasRobot(
            TraxxasRobotConfig(mavlink_url=f"udpout:127.0.0.1:{port}", cameras={}, connect_timeout_s=0.5)
        ).connect()

    from lerobot.cameras.opencv.configuration_opencv import OpenCVCameraConfig

    cams = {"center": OpenCVCameraConfig(index_or_path="/dev/cam_missing", width=640, height=480, fps=30)}
    robot = make_robot(rover, cameras=cams)
    with pytest.raises(ConnectionError, match="camera 'center'"):
        robot.connect()
    assert robot.link is None
    robot = make_robot(rover)  # the link was given back: a new robot connects fine
    robot.connect()
    robot.disconnect()


def test_mode_and_arming_on_connect_and_disconnect():
    with FakeRover(armed=False, mode="HOLD", heartbeat_s=0.2) as rover:
        robot = make_robot(rover, arm_on_connect=True, disarm_on_disconnect=True)
        robot.connect()
        assert rover.armed and rover.mode == 0  # MANUAL
        robot.disconnect()
        assert wait_until(lambda: not rover.armed, SLACK_S)
        with pytest.raises(ValueError, match="unknown ArduPilot Rover mode 'WARP'"):
            make_robot(rover, mode="WARP").connect()


def test_a_hung_companion_is_covered_by_the_autopilot():
    """The robot's own safety needs a running process; if it hangs, ArduPilot's does the rest."""
    params = {"RC_OVERRIDE_TIME": 0.5, "FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 0.5, "FS_TIMEOUT": 0.3}
    with FakeRover(params=params, heartbeat_s=0.2) as rover:
        robot = make_robot(rover)
        robot.connect()
        drive_for(robot, 0.2)
        assert rover.overridden() == [1, 3]
        robot.link._stop.set()  # the I/O thread stops dead: no release, no heartbeat
        assert wait_until(lambda: released(rover), 0.5 + SLACK_S)  # RC_OVERRIDE_TIME expiry
        assert wait_until(lambda: rover.failsafe_gcs and rover.mode == 4, 0.5 + 0.3 + 2 * SLACK_S)
        with pytest.raises(ConnectionError, match="link to the autopilot died"):
            robot.send_action(DRIVE)
        robot.disconnect()


def test_udpin_endpoint_where_the_autopilot_sends_first():
    import socket

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with FakeRover(url=f"udpout:127.0.0.1:{port}", heartbeat_s=0.2) as rover:
        robot = TraxxasRobot(
            TraxxasRobotConfig(mavlink_url=f"udpin:127.0.0.1:{port}", cameras={}, connect_timeout_s=3.0)
        )
        robot.connect()
        try:
            drive_for(robot, 0.2)
            assert rover.overridden() == [1, 3]
        finally:
            robot.disconnect()
        assert wait_until(lambda: released(rover), SLACK_S)
