"""When a fine-tuning round is due: one rule for the node and the replay.

Both run a round once `per_round` new keyframes wait, then `idle_rounds` more on an unchanged buffer. The node is
`live`: it runs rounds as fast as its device allows (per_round 1: a round whenever a new keyframe waits), and its
idle rounds start whenever keyframes stop arriving. A replay needs a fixed schedule to be deterministic: it honours
`keyframes_per_round` and runs its idle rounds at the end of the bag.
"""
from __future__ import annotations

from typing import Any


class RoundSchedule:
    def __init__(self, per_round: int, idle_rounds: int, live: bool) -> None:
        self.per_round = 1 if live else max(1, int(per_round))
        self.idle_rounds = int(idle_rounds)
        self.live = live
        self.idle = 0                 # rounds run on an unchanged buffer so far

    @classmethod
    def from_params(cls, params: dict[str, Any], live: bool) -> RoundSchedule:
        return cls(params["keyframes_per_round"], params["idle_rounds"], live)

    def due(self, cal: Any) -> bool:
        """Whether the calibrator `cal` should run a round now (counts it as idle when no new keyframe waits)."""
        if cal is None or not cal.ready():
            return False
        if cal.keyframes_since_round >= self.per_round:
            self.idle = 0
            return True
        if self.live and cal.keyframes_since_round == 0 and self.idle < self.idle_rounds:
            self.idle += 1
            return True
        return False
