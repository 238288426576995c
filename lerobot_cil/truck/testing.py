"""Helpers for tests and demos of the truck without hardware: the simulated autopilot and the
frame server wired to a `TraxxasRobotConfig`."""

import contextlib
import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

from lerobot_cil.contract import CAMERA_NAMES

# The parameter file the hardware guide tells the builder to load (the fake and SITL load it too).
ROVER_PARAM_FILE = Path(__file__).resolve().parents[2] / "hardware" / "ardupilot" / "rover.param"


def wait_until(condition: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll `condition` until it holds or `timeout_s` passes; bounded, never raises on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return condition()


def drive_until(robot, condition: Callable[[], bool], action: dict, timeout_s: float = 2.0) -> bool:
    """Send `action` at 50 Hz until `condition()` holds (bounded): on a loaded machine the first
    overrides can take a while to arrive."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        robot.send_action(action)
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def exercise_transmitter(t: float, period_s: float = 3.0, hands_off_s: float = 0.0) -> dict[int, int]:
    """A driver going through everything truck-check asks for, every `period_s`: both sticks
    (and their mixed copies) end to end, the command and mode switches through three positions,
    the follow and engage switches through two, each position held longer than ArduPilot's
    0.2 s switch debounce. For the first `hands_off_s`, while truck-check probes the overrides,
    hands off: sticks centred, switches low (the mode switch at HOLD in rover.param)."""
    if t < hands_off_s:
        return {1: 1500, 2: 1500, 3: 1500, 4: 1500, 5: 1000, 6: 1000, 7: 1000, 8: 1000}
    phase = (t % period_s) / period_s
    stick = 1000 if phase < 0.5 else 2000
    three = 1000 if phase < 1 / 3 else 1500 if phase < 2 / 3 else 2000
    two = 1000 if phase < 0.5 else 2000
    return {1: stick, 2: stick, 3: 3000 - stick, 4: 3000 - stick, 5: three, 6: two, 7: two, 8: three}


def zmq_cameras(port: int, width: int = 200, height: int = 88, fps: int = 30, names=CAMERA_NAMES) -> dict:
    """`cameras` for a TraxxasRobotConfig reading a FrameServer on 127.0.0.1:port."""
    from lerobot.cameras.zmq.configuration_zmq import ZMQCameraConfig

    return {
        name: ZMQCameraConfig(
            server_address="127.0.0.1",
            port=port,
            camera_name=name,
            width=width,
            height=height,
            fps=fps,
            timeout_ms=1000,
        )
        for name in names
    }


def zmq_cameras_cli(port: int, width: int = 200, height: int = 88, fps: int = 30, names=CAMERA_NAMES) -> str:
    """The same as a `--robot.cameras=` value for the stock CLIs."""
    entries = [
        f"{name}: {{type: zmq, server_address: 127.0.0.1, port: {port}, camera_name: {name}, "
        f"width: {width}, height: {height}, fps: {fps}, timeout_ms: 1000}}"
        for name in names
    ]
    return "{" + ", ".join(entries) + "}"


class SerialBridge:
    """A pseudo-terminal that carries a UDP MAVLink endpoint: the robot opens `path` as its
    serial port (pyserial, flock, termios and all) and talks to a `FakeRover` on `udp_port`.
    `unplug()` closes the far end, as pulling a USB serial adapter does: every read of the
    port then fails."""

    def __init__(self, udp_port: int):
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing: bytes pass as they are
        self.path = os.ttyname(self._slave)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind(("127.0.0.1", 0))
        self._target = ("127.0.0.1", udp_port)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="serial-bridge", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master, self._udp], [], [], 0.05)
                if self._master in ready:
                    self._udp.sendto(os.read(self._master, 4096), self._target)
                if self._udp in ready:
                    os.write(self._master, self._udp.recv(65536))
            except OSError:
                return  # unplugged

    def unplug(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._udp.close()

    def __enter__(self) -> "SerialBridge":
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._stop.is_set():
            self.unplug()
