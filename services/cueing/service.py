"""The cueing service: one platform pose command per physics frame.

Each vehicle state wakes the core (trigger input, latest value only: a late frame is skipped, never
queued behind), the selected algorithm turns it into a pose, and a :class:`PlatformCommand` carrying
that frame's id goes out on ``platform_command`` under this instance's name. Several instances can
run side by side (e.g. ``study`` and ``classical``); the platform follows one of them.

- Time is simulated time: ``dt`` is the difference of ``sim_time`` between successive states, so a
  skipped frame does not distort the filters.
- ``platform_state`` (latest) gives the delivered pose; the algorithm is primed from it and from the
  last second of vehicle states at the first frame, and on the ``prime`` control operation.
- A live parameter change (``params.set``, applied by the runtime between two frames) rebuilds the
  algorithm and primes it from the recent states and the last commanded pose: no jump, no reset.
- Control operations: ``prime`` (optional ``pose``: {pitch, roll, yaw} rad; default the delivered
  pose). ``status`` detail: algorithm, frames, last pose.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

from drivesim.common.config import ConfigError, Params, param
from drivesim.common.messages import Message, PlatformCommand, PlatformState, Pose, VehicleState
from drivesim.common.runtime import ControlError, Core, Inbox, Input, Output
from drivesim.services.cueing.base import (
    ALGORITHMS,
    AlgorithmParams,
    CueingAlgorithm,
    PlatformLimits,
    load_algorithm,
)

HISTORY_FRAMES = 90  # about one second at 90 Hz: what priming sees
NOMINAL_DT = 1.0 / 90.0
MAX_DT = 0.25  # a longer gap between frames (pause, reset) is stepped as one nominal frame
MIN_DT = 1e-5  # a shorter step than 100 kHz of physics is not simulated time but a broken stamp
ALGORITHM_KEYS = ("algorithm", "study", "classical", "plugin")
LIMIT_KEYS = ("pitch_min_deg", "pitch_max_deg", "roll_limit_deg", "yaw_limit_deg", "knee")


@dataclass
class CueingParams(Params):
    algorithm: str = param("study", "cueing algorithm: 'study', 'classical', or module:Class of a lab's plugin")
    study: dict[str, Any] = param({}, "overrides of the study algorithm's parameters (see docs/cueing.md)")
    classical: dict[str, Any] = param({}, "overrides of the classical washout's parameters (see docs/cueing.md)")
    plugin: dict[str, Any] = param({}, "parameters of a lab's plugin algorithm given as module:Class")
    term: int = param(0, "fencing term put in every command (set by the platform-side hot-swap)", min=0)
    pitch_min_deg: float = param(-4.4, "platform nose-down limit (H3, per the paper)", unit="deg", min=-30, max=-0.5)
    pitch_max_deg: float = param(6.6, "platform nose-up limit (H3, per the paper)", unit="deg", min=0.5, max=30)
    roll_limit_deg: float = param(9.0, "platform roll limit, each side (H3)", unit="deg", min=0.5, max=30)
    yaw_limit_deg: float = param(10.0, "platform yaw limit, each side (H3)", unit="deg", min=0.5, max=45)
    knee: float = param(
        0.8, "fraction of each limit where the soft limit starts to bend (0 = from centre)", min=0, max=0.95
    )

    def check(self) -> None:
        self.algorithm_class()
        for name in ("study", "classical"):
            load_algorithm(name).params_type.from_mapping(getattr(self, name), where=name)
        if self.algorithm not in ALGORITHMS:
            self.algorithm_params()

    def algorithm_class(self) -> type[CueingAlgorithm]:
        try:
            return load_algorithm(self.algorithm)
        except LookupError as exc:
            raise ConfigError(str(exc), "algorithm") from None

    def algorithm_params(self) -> AlgorithmParams:
        """The selected algorithm's parameters: its table (by registered name, else 'plugin')."""
        table = self.algorithm if self.algorithm in ALGORITHMS else "plugin"
        params = self.algorithm_class().params_type.from_mapping(getattr(self, table), where=table)
        assert isinstance(params, AlgorithmParams)
        return params

    def limits(self) -> PlatformLimits:
        return PlatformLimits.from_degrees(
            self.pitch_min_deg, self.pitch_max_deg, self.roll_limit_deg, self.yaw_limit_deg, self.knee
        )


def _pose_from_args(value: Any) -> Pose:
    if not isinstance(value, dict) or set(value) != {"pitch", "roll", "yaw"}:
        raise ControlError("pose must be {pitch, roll, yaw} in rad")
    try:
        angles = {k: float(v) for k, v in value.items()}
    except (TypeError, ValueError):
        raise ControlError("pose angles must be numbers (rad)") from None
    if not all(math.isfinite(a) and abs(a) < 1.0 for a in angles.values()):
        raise ControlError("pose angles must be finite and below 1 rad")
    return Pose(**angles)


def _finite(pose: Pose) -> bool:
    return math.isfinite(pose.pitch) and math.isfinite(pose.roll) and math.isfinite(pose.yaw)


class CueingService(Core):
    service = "cueing"
    realtime_priority = 10  # on the frame path between physics and the platform
    params_type = CueingParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.recent = collections.deque[VehicleState](maxlen=HISTORY_FRAMES)
        self.algo = self._build()
        self.primed = False
        # The inbox of the last step: a control operation reads the platform input from it too.
        self._inbox: Inbox | None = None
        self.last_pose = Pose(pitch=0.0, roll=0.0, yaw=0.0)
        self.last_frame: int | None = None
        self.frames = 0
        self.primed_from: dict[str, Any] = {}
        self._dt = NOMINAL_DT

    @property
    def p(self) -> CueingParams:
        assert isinstance(self.params, CueingParams)
        return self.params

    def _build(self) -> CueingAlgorithm:
        return self.p.algorithm_class()(self.p.algorithm_params(), self.p.limits())

    def inputs(self) -> dict[str, Input]:
        return {
            "state": Input("vehicle_state", mode="latest", trigger=True),
            # The delivered pose matters only when priming: taken then (pull), not decoded at
            # every platform tick while the next frame's state may be arriving.
            "platform": Input("platform_state", mode="latest", pull=True),
        }

    def outputs(self) -> dict[str, Output]:
        return {"command": Output("platform_command", {"instance": self.instance})}

    def delivered(self) -> Pose | None:
        """The pose the platform last reported delivering (None: no platform state yet)."""
        item = self._inbox.latest("platform") if self._inbox is not None else None
        if item is None or not isinstance(item.msg, PlatformState):
            return None
        return item.msg.delivered

    def prime(self, pose: Pose, source: str) -> None:
        self.algo.prime(list(self.recent), pose)
        self.primed = True
        frame = self.recent[-1].frame if self.recent else None
        self.primed_from = {"source": source, "frame": frame, **_pose_dict(pose)}
        self.counters.add("primes")

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        self._inbox = inbox
        item = inbox.fresh("state")
        if item is None:
            return []
        state: VehicleState = item.msg
        dt = self._frame_dt(state)
        if dt is None:
            return []
        if not self.primed:
            self.recent.append(state)
            delivered = self.delivered()
            self.prime(delivered or self.last_pose, "delivered" if delivered else "last command")
        pose = self.algo.step(state, dt)
        if not _finite(pose):
            # A plugin bug must not reach the motors: hold the last pose and start over from it.
            self.counters.add("nonfinite_poses")
            self.last_error = f"{self.algo.name} gave a non-finite pose at frame {state.frame}"
            pose = self.last_pose
            self.primed = False
        if not self.recent or self.recent[-1] is not state:
            self.recent.append(state)
        self.last_pose = pose
        self.last_frame = state.frame
        self.frames += 1
        command = PlatformCommand(
            frame=state.frame, pose=pose, instance=self.instance, algorithm=self.algo.name, term=self.p.term
        )
        return [("command", command)]

    def _frame_dt(self, state: VehicleState) -> float | None:
        """Simulated time since the previous frame; None for a frame already answered."""
        previous = self.recent[-1] if self.recent else None
        if self.last_frame is not None:
            if state.frame == self.last_frame:
                self.counters.add("duplicate_frames")
                return None
            if state.frame < self.last_frame:
                # Physics restarted: its history is not ours to filter across; carry on from our pose.
                self.counters.add("frame_restarts")
                self.recent.clear()
                self.primed = False
                return self._dt
            if state.frame > self.last_frame + 1:
                skipped = state.frame - self.last_frame - 1
                # Ten seconds' worth or more at once is no gap but a broken or hostile sender.
                self.counters.add("frame_jumps" if skipped > 900 else "frames_skipped", 1 if skipped > 900 else skipped)
        if previous is None:
            return self._dt
        dt = state.sim_time - previous.sim_time
        per_frame = dt / max(1, state.frame - previous.frame)
        if MIN_DT <= dt <= MAX_DT and per_frame >= MIN_DT:
            self._dt = per_frame  # per-frame dt for gaps after this
            return dt
        # A step of simulated time no physics makes (none, backwards, a denormal, or spread over
        # a jump of frames to almost nothing): stepped as one frame of the last good length. Left
        # as it came, 5e-324 s over two frames made the per-frame dt 0.0 and the filters divided
        # by it (seen under the flood).
        self.counters.add("bad_frame_dt")
        return self._dt

    def params_changed(self, changed: dict[str, Any]) -> None:
        if any(k in changed for k in (*ALGORITHM_KEYS, *LIMIT_KEYS)):
            self.algo = self._build()
            if self.primed:
                self.prime(self.last_pose, "params change")

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        if op == "prime":
            if "pose" in args:
                pose, source = _pose_from_args(args["pose"]), "given"
            elif (delivered := self.delivered()) is not None:
                pose, source = delivered, "delivered"
            else:
                raise ControlError("no platform_state received yet; give pose={pitch, roll, yaw}")
            self.prime(pose, source)
            return dict(self.primed_from)
        raise ControlError(f"unknown operation {op!r}; cueing knows prime")

    def status_detail(self) -> dict[str, Any]:
        return {
            "algorithm": self.algo.name,
            "term": self.p.term,
            "frames": self.frames,
            "last_frame": self.last_frame,
            "last_pose": _pose_dict(self.last_pose),
            "last_pose_deg": {k: math.degrees(v) for k, v in _pose_dict(self.last_pose).items()},
            "primed_from": self.primed_from,
            "internal": self.algo.detail(),
        }


def _pose_dict(pose: Pose) -> dict[str, float]:
    return {"pitch": pose.pitch, "roll": pose.roll, "yaw": pose.yaw}
