"""When a car is blocked: stopped by a collision and not moving on.

The benchmark's failures mostly end against a wall, where the car sits until the route's timeout
(up to two minutes on a navigation route), which is most of a bad row's benchmark time. As the
CARLA leaderboard ends an episode whose agent is blocked, the benchmark may end one once the car
has stayed within `STILL_RADIUS_M` of one place for a stated time after a collision
(`Simulation(end_when_blocked_s=...)`). Every episode records those spells (`stalls`), whether
or not they ended it, so that the rule can be checked against outcomes: a spell that a car later
drove out of to reach its goal is an outcome the rule would have changed.
"""

import math

COLLISIONS = ("collision_static", "collision_vehicle", "collision_pedestrian")
STILL_RADIUS_M = 1.0  # a car that stays this close to one place has not moved on
# A stop counts as caused by a collision that began at most this long before the car came to rest
# (it may bounce back or scrape on a little before it stops).
COLLISION_SLACK_S = 2.0
RECORD_MIN_S = 3.0  # spells shorter than this are not recorded (a bump and drive on)


class StallWatch:
    """Follows one episode: the spells in which the car has stood still since a collision."""

    def __init__(self, x: float, y: float):
        self.anchor = (x, y)  # where the current still spell began
        self.since = 0.0  # when it began
        self.last_collision: float | None = None  # when the latest collision began
        self.stalls: list[list[float]] = []  # [start s, length s] of each recorded spell

    def update(self, t: float, x: float, y: float, onsets: dict[str, bool], touching: bool) -> float:
        """After the step that ends at time `t` (`touching`: the car is in contact with something
        now): how long the car has stood still since a collision stopped it (0 if it has not).
        A collision that began while the car already stood (it waited, then was touched) counts
        from its own start, not from the wait's; one that began while the car still moved (it
        scraped along, then stopped) counts from the stop."""
        if any(onsets.get(name, False) for name in COLLISIONS):
            self.last_collision = t
        if math.hypot(x - self.anchor[0], y - self.anchor[1]) > STILL_RADIUS_M:
            self.anchor, self.since = (x, y), t
        if self.last_collision is None:
            return 0.0
        if not (touching or self.last_collision >= self.since - COLLISION_SLACK_S):
            return 0.0  # the car came to rest long after its last collision, and touches nothing
        start = max(self.since, self.last_collision)
        length = t - start
        if length >= RECORD_MIN_S - 1e-9:
            if self.stalls and self.stalls[-1][0] == round(start, 3):
                self.stalls[-1][1] = round(length, 3)
            else:
                self.stalls.append([round(start, 3), round(length, 3)])
        return length


def outcome_changes(episodes: list[dict], blocked_s: float) -> dict:
    """What ending episodes at `blocked_s` of a collision stall would have done to these records
    (the benchmark's, driven without the rule): the successful episodes it would have failed
    (outcomes changed), the failures it ends, and the simulated seconds it saves."""
    changed, ended, saved = [], 0, 0.0
    for e in episodes:
        first = next((start for start, length in e.get("stalls", []) if length >= blocked_s), None)
        if first is None:
            continue
        if e["success"]:
            changed.append(e)
        else:
            ended += 1
            saved += max(0.0, e["time_s"] - (first + blocked_s))
    return {
        "blocked_s": blocked_s,
        "outcomes_changed": len(changed),
        "failures_ended": ended,
        "seconds_saved": saved,
    }
