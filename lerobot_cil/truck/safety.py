"""What the truck is sent on each control tick, and why: the safety logic, free of I/O.

Driving needs a fresh, finite action, a live autopilot, working cameras and no driver takeover.
When any of that fails, the truck gets neutral (straight, no throttle) for `safe_neutral_s` and
then the overrides are released, so ArduPilot falls back to the transmitter's sticks. Nothing is
overridden before the first action arrives.
"""

import logging
from dataclasses import dataclass

logger = logging.getLogger(__name__)

# Reasons, as reported in logs and `TraxxasRobot.safety_events`.
WATCHDOG = "watchdog: no new action"
NON_FINITE = "non-finite action"
VEHICLE_LOST = "autopilot heartbeat lost"
CAMERA_LOST = "camera stopped delivering"
TAKEOVER = "driver takeover"
DISCONNECT = "disconnect"


@dataclass
class Target:
    pulses: dict[int, int]  # channel -> pulse to drive with
    at: float  # time.monotonic() the action arrived


class SafetySupervisor:
    def __init__(
        self,
        neutral: dict[int, int],
        watchdog_s: float,
        vehicle_timeout_s: float,
        safe_neutral_s: float,
    ):
        self.neutral = dict(neutral)
        self.watchdog_s = watchdog_s
        self.vehicle_timeout_s = vehicle_timeout_s
        self.safe_neutral_s = safe_neutral_s
        self.target: Target | None = None
        self.latched: str | None = None  # a fault that stays until disconnect (camera loss)
        self.rejected: str | None = None  # the last action was refused (NaN); cleared by a good one
        self.safe_reason: str | None = None
        self.safe_since: float | None = None
        self.events: list[tuple[float, str]] = []  # (time, reason) each time the safe state is entered
        self.drove = False  # nothing to make safe before the first action

    def drive(self, pulses: dict[int, int], now: float) -> None:
        self.target = Target(dict(pulses), now)
        self.rejected = None
        self.drove = True

    def reject(self, reason: str, now: float) -> None:
        self.rejected = reason
        self.target = None

    def latch(self, reason: str) -> None:
        self.latched = reason

    def reason(self, now: float, vehicle_seen_at: float | None, takeover: bool) -> str | None:
        """Why the truck must not be driven now, or None."""
        if self.latched is not None:
            return self.latched
        if vehicle_seen_at is None or now - vehicle_seen_at > self.vehicle_timeout_s:
            return VEHICLE_LOST
        if takeover:
            return TAKEOVER
        if self.rejected is not None:
            return self.rejected
        if self.target is not None and now - self.target.at > self.watchdog_s:
            return WATCHDOG
        return None

    def tick(self, now: float, vehicle_seen_at: float | None, takeover: bool) -> dict[int, int | None] | None:
        """The override to send now: pulses, None per channel to release, or None for nothing."""
        reason = self.reason(now, vehicle_seen_at, takeover)
        if reason is not None and not self.drove:
            return None  # never overridden: the radio is in control already
        if reason is None:
            self._leave_safe(now)
            if self.target is None:
                return None  # nothing commanded yet: leave the radio in control
            return dict(self.target.pulses)
        if self.safe_reason != reason:
            if self.safe_reason is None:
                self.safe_since = now
                then = "overrides released" if reason == TAKEOVER else "neutral, then overrides released"
                logger.warning("truck safe state (%s): %s", reason, then)
            else:
                logger.warning("truck safe state now because of: %s", reason)
            self.safe_reason = reason
            self.events.append((now, reason))
        if reason == TAKEOVER:
            # The driver is steering: hand the channels back at once, no neutral in between.
            return dict.fromkeys(self.neutral)
        assert self.safe_since is not None
        if now - self.safe_since < self.safe_neutral_s:
            return dict(self.neutral)
        return dict.fromkeys(self.neutral)

    def _leave_safe(self, now: float) -> None:
        if self.safe_reason is not None:
            logger.info("truck safe state over (%s cleared)", self.safe_reason)
            # A stale target from before the fault must not drive the truck again.
            if self.target is not None and self.target.at < (self.safe_since or now):
                self.target = None
        self.safe_reason = None
        self.safe_since = None


class TakeoverDetector:
    """A driver moving the sticks while the policy drives: |stick| > threshold for hold_s."""

    def __init__(self, threshold: float, hold_s: float, reengage_after_s: float):
        self.threshold = threshold
        self.hold_s = hold_s
        self.reengage_after_s = reengage_after_s
        self.active = False
        self.count = 0
        self._moved_since: float | None = None
        self._centred_since: float | None = None

    def update(self, sticks: tuple[float, float] | None, now: float) -> bool:
        """`sticks` is (steering, throttle) in [-1, 1], or None when the radio is not heard."""
        moved = sticks is not None and max(abs(sticks[0]), abs(sticks[1])) > self.threshold
        if moved:
            self._centred_since = None
            if self._moved_since is None:
                self._moved_since = now
            if not self.active and now - self._moved_since >= self.hold_s:
                self.active = True
                self.count += 1
                logger.warning("driver takeover #%d: policy disengaged, the transmitter drives", self.count)
        else:
            self._moved_since = None
            if self.active and sticks is not None and self.reengage_after_s > 0:
                if self._centred_since is None:
                    self._centred_since = now
                if now - self._centred_since >= self.reengage_after_s:
                    self.active = False
                    logger.warning("sticks centred for %.1f s: policy re-engaged", self.reengage_after_s)
        return self.active
