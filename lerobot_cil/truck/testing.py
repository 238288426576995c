"""Helpers for tests and demos of the truck without hardware: the simulated autopilot and the
frame server wired to a `TraxxasRobotConfig`."""

import time
from collections.abc import Callable

from lerobot_cil.contract import CAMERA_NAMES


def wait_until(condition: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll `condition` until it holds or `timeout_s` passes; bounded, never raises on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return condition()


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
