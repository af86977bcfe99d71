"""A lab's own cueing algorithm, loaded by module path: pitch only, from the specific force."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from drivesim.common.config import param
from drivesim.common.messages import Pose, VehicleState
from drivesim.services.cueing.base import GRAVITY, AlgorithmParams, CueingAlgorithm, approach_zero


@dataclass
class PitchOnlyParams(AlgorithmParams):
    gain: float = param(0.3, "pitch per specific force, fraction of the gravity tilt", min=0, max=1)


class PitchOnly(CueingAlgorithm):
    name = "pitch_only"
    params_type = PitchOnlyParams

    def prime(self, recent_states: Sequence[VehicleState], delivered_pose: Pose) -> None:
        self.offset = delivered_pose.pitch - (self._pitch(recent_states[-1]) if recent_states else 0.0)

    def _pitch(self, state: VehicleState) -> float:
        assert isinstance(self.params, PitchOnlyParams)
        return self.params.gain * max(-GRAVITY, min(GRAVITY, state.fx)) / GRAVITY

    def step(self, state: VehicleState, dt: float) -> Pose:
        self.offset = approach_zero(self.offset, dt, 1.0, math.radians(2.0))
        return self.limits.soft(self._pitch(state) + self.offset, 0.0, 0.0)
