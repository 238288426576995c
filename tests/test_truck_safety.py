"""The safety logic on its own (no I/O): who may drive, and when a stop ends."""

from lerobot_cil.truck import safety
from lerobot_cil.truck.safety import Engagement, OverrideReadback, SafetySupervisor

NEUTRAL = {1: 1500, 3: 1500}


def test_a_driver_stop_latches_until_the_engage_switch_goes_down_and_stays_up():
    e = Engagement(has_switch=True, reengage_after_s=0.0)
    assert e.update(0.0, None, switch_up=True, calm=True) is None
    assert e.update(0.1, safety.TAKEOVER, switch_up=True, calm=False) == f"{safety.TAKEOVER} #1"
    assert e.update(0.2, None, switch_up=True, calm=True) == f"{safety.TAKEOVER} #1"  # sticks back: no
    assert e.update(0.3, None, switch_up=False, calm=True) is not None  # down...
    assert e.update(0.34, None, switch_up=True, calm=True) is not None  # ...one frame up: a glitch?
    assert e.update(0.38, None, switch_up=False, calm=True) is not None
    assert e.update(0.50, None, switch_up=True, calm=True) is not None
    assert e.update(0.75, None, switch_up=True, calm=True) is None  # up for 0.25 s: handed back
    assert e.takeovers == 1
    assert e.update(0.8, None, switch_up=False, calm=True) == safety.ENGAGE_SWITCH_OFF  # a level, too


def test_the_engage_switch_may_go_down_during_the_stop_but_only_a_flip_up_after_it_hands_back():
    hold = f"{safety.NOT_DRIVING_MODE}: the autopilot is in HOLD"
    e = Engagement(has_switch=True, reengage_after_s=0.0)
    e.update(0.0, hold, switch_up=True, calm=False)
    e.update(0.1, hold, switch_up=False, calm=False)  # down while in HOLD...
    assert e.update(0.5, None, switch_up=False, calm=True) == hold  # ...MANUAL again, still down
    assert e.update(0.6, None, switch_up=True, calm=True) == hold
    assert e.update(0.85, None, switch_up=True, calm=True) is None  # up for 0.25 s: handed back
    # Down and up again while the stop lasts is no hand-back: the switch must go down again.
    e.update(1.0, hold, switch_up=True, calm=False)
    e.update(1.1, hold, switch_up=False, calm=False)
    e.update(1.2, hold, switch_up=True, calm=False)
    assert e.update(2.0, None, switch_up=True, calm=True) == hold
    assert e.update(2.5, None, switch_up=True, calm=True) == hold
    e.update(2.6, None, switch_up=False, calm=True)
    e.update(2.7, None, switch_up=True, calm=True)
    assert e.update(2.95, None, switch_up=True, calm=True) is None


def test_without_a_switch_only_a_timer_asked_for_hands_back():
    never = Engagement(has_switch=False, reengage_after_s=0.0)
    never.update(0.0, safety.TAKEOVER, switch_up=None, calm=False)
    assert never.update(100.0, None, switch_up=None, calm=True) is not None
    timer = Engagement(has_switch=False, reengage_after_s=2.0)
    timer.update(0.0, f"{safety.RC_LOST}: no RC_CHANNELS for 0.6 s", switch_up=None, calm=False)
    assert timer.update(1.0, None, switch_up=None, calm=True) is not None
    assert timer.update(1.5, None, switch_up=None, calm=False) is not None  # moved: start again
    assert timer.update(3.0, None, switch_up=None, calm=True) is not None
    assert timer.update(5.0, None, switch_up=None, calm=True) is None
    # The next stop starts the timer again: calm sticks from before it do not count.
    assert timer.update(5.1, None, switch_up=None, calm=True) is None
    timer.update(5.2, safety.TAKEOVER, switch_up=None, calm=False)
    assert timer.update(5.3, None, switch_up=None, calm=True) is not None
    assert timer.update(7.3, None, switch_up=None, calm=True) is None


def test_a_stop_before_the_radio_was_ever_heard_does_not_latch():
    e = Engagement(has_switch=True, reengage_after_s=0.0)
    assert e.update(0.0, f"{safety.RC_LOST}: not yet", switch_up=None, calm=False, latch=False) is not None
    assert e.update(0.1, None, switch_up=True, calm=True) is None


def test_faults_latch_and_action_stops_end_with_the_next_action():
    s = SafetySupervisor(NEUTRAL, watchdog_s=0.25, safe_neutral_s=0.25)
    assert s.tick(0.0) is None  # nothing commanded: the radio keeps control
    s.drive({1: 1700, 3: 1600}, 0.0)
    assert s.tick(0.1) == {1: 1700, 3: 1600}
    assert s.tick(0.3) == NEUTRAL  # watchdog
    assert s.tick(0.56) == {1: None, 3: None}  # then released
    s.drive({1: 1700, 3: 1600}, 0.6)
    assert s.tick(0.61) == {1: 1700, 3: 1600}
    s.latch(safety.CAMERA_LOST)
    s.drive({1: 1700, 3: 1600}, 0.7)
    assert s.tick(0.71) == NEUTRAL and s.tick(1.0) == {1: None, 3: None}
    assert [reason for _, reason in s.events] == [safety.WATCHDOG, safety.CAMERA_LOST]


def test_the_release_is_repeated_for_a_while_then_nothing_is_sent():
    # ArduPilot takes every override message, a release too, as fresh RC input: repeating the
    # release for ever would keep its own radio failsafe from seeing a dead receiver.
    s = SafetySupervisor(NEUTRAL, watchdog_s=0.25, safe_neutral_s=0.25)
    s.drive({1: 1700, 3: 1600}, 0.0)
    assert s.tick(0.01) == {1: 1700, 3: 1600}
    assert s.tick(0.3) == NEUTRAL  # watchdog at 0.3: neutral until 0.55
    assert s.tick(0.56) == s.tick(0.56 + safety.RELEASE_FOR_S - 0.01) == {1: None, 3: None}
    assert s.tick(0.561 + safety.RELEASE_FOR_S) is None and s.tick(60.0) is None
    s.drive({1: 1700, 3: 1600}, 61.0)  # the next good action drives again, and a new stop releases again
    assert s.tick(61.01) == {1: 1700, 3: 1600}
    assert s.tick(61.3) == NEUTRAL and s.tick(61.6) == {1: None, 3: None}
    # A takeover releases at once, and for as long.
    assert s.tick(70.0, blocked=safety.TAKEOVER, release_at_once=True) is None  # still released
    s.drive({1: 1700, 3: 1600}, 71.0)
    assert s.tick(71.01) == {1: 1700, 3: 1600}
    assert s.tick(71.02, blocked=safety.TAKEOVER, release_at_once=True) == {1: None, 3: None}
    assert s.tick(71.021 + safety.RELEASE_FOR_S, blocked=safety.TAKEOVER, release_at_once=True) is None
    # A takeover in the middle of a neutral phase releases at once, for the whole time.
    s.drive({1: 1700, 3: 1600}, 80.0)
    assert s.tick(80.01) == {1: 1700, 3: 1600} and s.tick(80.3) == NEUTRAL
    assert s.tick(80.4, blocked=safety.TAKEOVER, release_at_once=True) == {1: None, 3: None}
    assert s.tick(80.4 + safety.RELEASE_FOR_S - 0.01, blocked=safety.TAKEOVER, release_at_once=True) == {
        1: None,
        3: None,
    }


def test_a_stop_while_nothing_is_overridden_sends_nothing():
    # An action that arrives during a driver-level stop (a disarmed truck, say) was never sent:
    # there is nothing to make safe, and neutral would override the driver's own sticks.
    s = SafetySupervisor(NEUTRAL, watchdog_s=0.25, safe_neutral_s=0.25)
    disarmed = f"{safety.DISARMED}: the autopilot is disarmed"
    s.drive({1: 1700, 3: 1600}, 0.0)
    assert all(s.tick(t, blocked=disarmed) is None for t in (0.0, 0.1, 0.2))
    assert s.events == []
    s.drive({1: 1700, 3: 1600}, 0.3)
    assert s.tick(0.31) == {1: 1700, 3: 1600}
    assert s.tick(0.32, blocked=disarmed) == NEUTRAL  # now it was driving: neutral, then release
    # A stop's neutral that ends before any new action lets go at once (the stale action is
    # dropped): left alone, ArduPilot would hold the neutral for RC_OVERRIDE_TIME.
    assert s.tick(0.4) == {1: None, 3: None}
    assert s.tick(0.41 + safety.RELEASE_FOR_S) is None
    assert [reason for _, reason in s.events] == [disarmed]


def test_overrides_are_confirmed_by_what_rc_channels_reports():
    r = OverrideReadback(check_s=0.5)
    rc = [1500] * 18
    r.sent(0.0, {1: 1700, 3: 1600})
    assert r.check(rc, 0.04) is None  # the first report may predate our override
    rc[0], rc[2] = 1700, 1600
    assert r.check(rc, 0.08) is None
    rc[0], rc[2] = 1500, 1500  # from now on it ignores us
    for t in (0.1, 0.3, 0.5):
        r.sent(t, {1: 1700, 3: 1600})
        assert r.check(rc, t) is None
    r.sent(0.62, {1: 1700, 3: 1600})
    assert r.check(rc, 0.62) == "sent ch1=1700, ch3=1600 for 0.52 s, RC_CHANNELS reports ch1=1500, ch3=1500"
    r.sent(0.7, {1: None, 3: None})  # a release ends the check
    assert r.check(rc, 0.9) is None
