"""What the truck is sent on each control tick, and why: the safety logic, free of I/O.

Driving needs a fresh, finite action, a live autopilot that applies our overrides, working
cameras, a heard transmitter, an armed autopilot in the driving mode and the driver's consent (no
takeover, the engage switch up). When any of that fails, the truck gets neutral (straight, no throttle) for
`safe_neutral_s` and then the overrides are released, so ArduPilot falls back to the
transmitter's sticks; after `RELEASE_FOR_S` of releases the companion sends no overrides at all.
Nothing is overridden before the first action that may drive, and a stop while nothing is
overridden sends nothing (no neutral over the driver's sticks).

Three kinds of stop:
- faults (camera, autopilot or link lost, overrides ignored, I/O thread failed or stalled) latch until
  disconnect, and the robot raises an error that says why on the next call;
- driver-level stops (takeover, transmitter lost, the mode switch leaving the driving mode, the
  autopilot disarmed, driven by hand after arming) latch until the driver re-engages on purpose
  (`Engagement`);
- action stops (no new action: watchdog; a NaN action) end with the next good action.
"""

import logging
from collections import deque
from dataclasses import dataclass

logger = logging.getLogger(__name__)

# Reasons, as reported in logs and `TraxxasRobot.safety_events` ("REASON" or "REASON: detail").
WATCHDOG = "watchdog: no new action"
NON_FINITE = "non-finite action"
VEHICLE_LOST = "autopilot heartbeat lost"
LINK_DEAD = "MAVLink link dead"
IO_FAILURE = "MAVLink I/O thread failed"
IO_STALLED = "MAVLink I/O thread stalled"
CAMERA_LOST = "camera stopped delivering"
OVERRIDES_IGNORED = "overrides ignored by the autopilot"
TAKEOVER = "driver takeover"
RC_LOST = "RC telemetry lost"
RECEIVER_FAILSAFE = "receiver failsafe"
NOT_DRIVING_MODE = "autopilot not in the driving mode"
DISARMED = "autopilot disarmed"
HAND_DRIVEN = "the driver drives"  # armed and driven off by hand before the companion drove
ENGAGE_SWITCH_OFF = "engage switch off"
ROUTE_UNSURE = "mission route unsure"  # --robot.route_fallback=hold
MISSION_GOAL = "mission goal reached"
DISCONNECT = "disconnect"

# Seconds the release is repeated, then nothing is sent. ArduPilot counts every override message,
# a release too, as fresh RC input (RC_Channels::read_input), so releasing for ever would hold off
# its own radio failsafe (no receiver input for 0.5 s) while the driver drives by hand. At least
# 25 releases (a tick every 20 ms, and one per action that arrives); were all of them lost,
# RC_OVERRIDE_TIME would end the overrides anyway.
RELEASE_FOR_S = 0.5


class TruckFault(RuntimeError):
    """A fault that stopped the truck; it stays until disconnect."""


class CameraFault(TruckFault):
    pass


class OverridesIgnored(TruckFault):
    pass


class LinkFault(TruckFault, ConnectionError):
    pass


@dataclass
class Target:
    pulses: dict[int, int]  # channel -> pulse to drive with
    at: float  # time.monotonic() the action arrived


class SafetySupervisor:
    def __init__(
        self,
        neutral: dict[int, int],
        watchdog_s: float,
        safe_neutral_s: float,
    ):
        self.neutral = dict(neutral)
        self.watchdog_s = watchdog_s
        self.safe_neutral_s = safe_neutral_s
        self.target: Target | None = None
        self.latched: str | None = None  # a fault that stays until disconnect
        self.latched_detail = ""
        self.rejected: str | None = None  # the last action was refused (NaN); cleared by a good one
        self.safe_reason: str | None = None
        self.safe_since: float | None = None
        # Whether the last pulses sent were an override (an action or a stop's neutral), and
        # when the release after it began: a stop makes safe only what was overridden.
        self.overriding = False
        self.released_since: float | None = None
        self.drove = False  # whether any action has been sent to the truck yet
        self.events: list[tuple[float, str]] = []  # (time, reason) each time the safe state is entered

    def drive(self, pulses: dict[int, int], now: float) -> None:
        self.target = Target(dict(pulses), now)
        self.rejected = None

    def reject(self, reason: str, now: float) -> None:
        self.rejected = reason
        self.target = None

    def latch(self, reason: str, detail: str = "") -> None:
        if self.latched is None:
            self.latched, self.latched_detail = reason, detail
            logger.error("truck fault: %s%s", reason, f" ({detail})" if detail else "")

    def reason(self, now: float, blocked: str | None) -> str | None:
        """Why the truck must not be driven now, or None."""
        if self.latched is not None:
            return self.latched
        if blocked is not None:
            return blocked
        if self.rejected is not None:
            return self.rejected
        if self.target is not None and now - self.target.at > self.watchdog_s:
            return WATCHDOG
        return None

    def tick(
        self, now: float, blocked: str | None = None, release_at_once: bool = False
    ) -> dict[int, int | None] | None:
        """The override to send now: pulses, None per channel to release, or None for nothing.

        `blocked` is a stop the robot found this tick (a driver-level stop); `release_at_once`
        skips the neutral phase (a takeover: the driver is steering already).
        """
        reason = self.reason(now, blocked)
        if reason is None:
            self._leave_safe(now)
            if self.target is not None:
                self.overriding, self.released_since, self.drove = True, None, True
                return dict(self.target.pulses)
            if self.overriding:  # a stop's neutral, ended before a new action came: let go
                self.overriding, self.released_since = False, now
        else:
            if self.drove:  # before the first drive there is nothing to report
                self._enter_safe(reason, now, release_at_once)
            if self.overriding:
                assert self.safe_since is not None
                if not release_at_once and now - self.safe_since < self.safe_neutral_s:
                    return dict(self.neutral)
                self.overriding, self.released_since = False, now
        if self.released_since is not None and now - self.released_since < RELEASE_FOR_S:
            return dict.fromkeys(self.neutral)
        return None  # the radio is in control: ArduPilot's own radio failsafe watches it

    def _enter_safe(self, reason: str, now: float, release_at_once: bool) -> None:
        if self.safe_reason == reason:
            return
        if self.safe_reason is None:
            self.safe_since = now
            if self.overriding:
                then = "overrides released" if release_at_once else "neutral, then overrides released"
            else:
                then = "nothing was overridden"
            logger.warning("truck safe state (%s): %s", reason, then)
        else:
            logger.warning("truck safe state now because of: %s", reason)
        self.safe_reason = reason
        self.events.append((now, reason))

    def _leave_safe(self, now: float) -> None:
        if self.safe_reason is not None:
            logger.info("truck safe state over (%s cleared)", self.safe_reason)
            # A stale target from before the fault must not drive the truck again.
            if self.target is not None and self.target.at < (self.safe_since or now):
                self.target = None
        self.safe_reason = None
        self.safe_since = None


class Held:
    """True once a condition has held without a break for `duration_s`."""

    def __init__(self, duration_s: float):
        self.duration_s = duration_s
        self._since: float | None = None

    def update(self, condition: bool, now: float) -> bool:
        if not condition:
            self._since = None
            return False
        if self._since is None:
            self._since = now
        return now - self._since >= self.duration_s


class TakeoverDetector:
    """A driver moving the sticks while the policy drives: |stick| > threshold for hold_s."""

    def __init__(self, threshold: float, hold_s: float):
        self.threshold = threshold
        self._moved = Held(hold_s)

    def update(self, sticks: tuple[float, float] | None, now: float) -> bool:
        """`sticks` is (steering, throttle) in [-1, 1], or None when the radio is not heard."""
        return self._moved.update(
            sticks is not None and max(abs(sticks[0]), abs(sticks[1])) > self.threshold, now
        )


class Engagement:
    """Whether the driver lets the companion drive.

    A driver-level stop latches: after a takeover, a lost transmitter, the mode switch leaving
    the driving mode or a disarm, the companion keeps its hands off until the driver hands back on purpose:
    the engage switch flipped down and up again, or, without one, sticks centred for
    `reengage_after_s` (if > 0). The switch may go down while the stop lasts, but only a flip up
    after it ended hands back. The engage switch down is also a plain "hands off".
    """

    def __init__(self, has_switch: bool, reengage_after_s: float, switch_debounce_s: float = 0.2):
        self.has_switch = has_switch
        self.reengage_after_s = reengage_after_s
        self.latched: str | None = None
        self.reason: str | None = None  # why the companion may not drive now (None: it may)
        self.takeovers = 0
        self._switch_was_down = False
        # The switch must read up this long to hand back (one corrupt frame is not the driver;
        # ArduPilot debounces its own switches 0.2 s).
        self._up = Held(switch_debounce_s)
        self._calm = Held(reengage_after_s)

    def update(
        self, now: float, stop: str | None, switch_up: bool | None, calm: bool, latch: bool = True
    ) -> str | None:
        """`stop`: a driver-level stop now; `switch_up`: the engage switch (None: not heard);
        `calm`: sticks heard and centred; `latch=False` for a stop that needs no re-engage
        (the transmitter not heard yet after connect)."""
        if stop is not None:
            if latch and self.latched is None:
                self.latched = stop
                self._switch_was_down = False
                if stop.startswith(TAKEOVER):
                    self.takeovers += 1
                    stop = f"{TAKEOVER} #{self.takeovers}"
                    self.latched = stop
                # The goal is the route's end, not a stop to hand back from: the driver has the
                # truck until the robot reconnects (with a mission to drive).
                then = "the transmitter drives" if stop == MISSION_GOAL else self.how_to_reengage()
                logger.warning("%s: the companion stops driving, %s", stop, then)
            elif self.latched is not None and switch_up is not None:
                # The switch put down while the stop lasts (in HOLD, disarmed) counts if it is
                # still down when the stop ends: the flip up after that hands back.
                self._switch_was_down = not switch_up
            self._up.update(False, now)  # the hand-back (flip up, or calm sticks) starts after the stop
            self._calm.update(False, now)
            self.reason = self.latched or stop
            return self.reason
        if self.latched is not None and not self._reengaged(now, switch_up, calm):
            self.reason = self.latched
            return self.reason
        if self.latched is not None:
            logger.warning("%s over: the driver hands back, the companion drives again", self.latched)
            self.latched = None
        self.reason = ENGAGE_SWITCH_OFF if self.has_switch and switch_up is not True else None
        return self.reason

    def how_to_reengage(self) -> str:
        if self.has_switch:
            return "the transmitter drives; flip the engage switch down and up to hand back"
        if self.reengage_after_s > 0:
            return f"the transmitter drives; centred sticks for {self.reengage_after_s:g} s hand back"
        return "the transmitter drives until the robot reconnects (no engage switch configured)"

    def _reengaged(self, now: float, switch_up: bool | None, calm: bool) -> bool:
        if self.has_switch:
            self._switch_was_down = self._switch_was_down or switch_up is False
            return self._up.update(bool(switch_up), now) and self._switch_was_down
        return self.reengage_after_s > 0 and self._calm.update(calm, now)


class OverrideReadback:
    """ArduPilot reports an overridden channel in RC_CHANNELS at the override value; an override
    it ignores (a GCS sysid mismatch, RC_OVERRIDE_TIME 0, RC_OPTIONS "ignore overrides") never
    shows up there. No confirmation for `check_s` while overriding is a fault."""

    def __init__(self, check_s: float):
        self.check_s = check_s
        self._sent: deque[tuple[float, dict[int, int]]] = deque()
        self._since: float | None = None  # overriding without a break since
        self._first_miss: float | None = None  # the first report since then not showing our values
        self._rc_at: float | None = None

    def sent(self, now: float, channels: dict[int, int | None] | None) -> None:
        if channels and all(v is not None for v in channels.values()):
            if self._since is None:
                self._since = now
            self._sent.append((now, dict(channels)))  # type: ignore[arg-type]
            while self._sent and self._sent[0][0] < now - self.check_s - 0.5:
                self._sent.popleft()
        elif channels is not None:  # a release
            self._since = self._first_miss = None
            self._sent.clear()

    def check(self, rc: list[int], rc_at: float | None) -> str | None:
        """None while the overrides are confirmed, else what was sent and what is reported.

        Judged on the reports themselves: RC_CHANNELS that stop coming are RC telemetry loss,
        not ignored overrides."""
        if self._since is None or rc_at is None or rc_at == self._rc_at or rc_at < self._since:
            return None
        self._rc_at = rc_at
        if any(t <= rc_at and all(rc[c - 1] == p for c, p in sent.items()) for t, sent in self._sent):
            self._first_miss = None
            return None
        if self._first_miss is None:
            self._first_miss = rc_at
        if rc_at - self._first_miss < self.check_s or not self._sent:
            return None
        sent = self._sent[-1][1]
        return (
            "sent "
            + ", ".join(f"ch{c}={p}" for c, p in sorted(sent.items()))
            + f" for {rc_at - self._first_miss:.2f} s, RC_CHANNELS reports "
            + ", ".join(f"ch{c}={rc[c - 1]}" for c in sorted(sent))
        )
