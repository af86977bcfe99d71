"""The cueing core without the bus: one command per frame, parameters, priming, control, status."""

from __future__ import annotations

import itertools
import math
import weakref
from typing import Any

import pytest

from drivesim.common.bus import Received
from drivesim.common.config import ConfigError
from drivesim.common.messages import PlatformCommand, PlatformState, Pose, VehicleState
from drivesim.common.runtime import ControlError, Inbox
from drivesim.services.cueing.base import GRAVITY
from drivesim.services.cueing.service import CueingParams, CueingService
from drivesim.services.cueing.study import StudyCueing, StudyParams
from drivesim.services.registry import load_core_class
from tests.support.messages import platform_state

from .states import DT, vehicle_state


def make(instance: str = "study", **params: Any) -> CueingService:
    return CueingService(CueingParams.from_mapping(params), instance)


# One inbox per core for its whole life, cleared after each step: what the shell does.
_INBOXES: weakref.WeakKeyDictionary[CueingService, Inbox] = weakref.WeakKeyDictionary()


def feed(core: CueingService, state: VehicleState | None, platform: PlatformState | None = None) -> list[Any]:
    inbox = _INBOXES.setdefault(core, Inbox())
    if state is not None:
        inbox.put_latest("state", Received(state, "drivesim/t/physics/state", 0, 0))
    if platform is not None:
        inbox.put_latest("platform", Received(platform, "drivesim/t/platform/state", 0, 0))
    try:
        return [msg for _name, msg in core.step(0, inbox)]
    finally:
        inbox.clear_step()


def test_one_command_per_frame_with_that_frames_id_instance_and_term() -> None:
    core = make("study", term=3)
    assert core.inputs()["state"].trigger and core.inputs()["state"].mode == "latest"
    assert core.outputs()["command"].values == {"instance": "study"}
    for k in range(900):  # 10 s: the start-up blend from the zero pose has faded
        (cmd,) = feed(core, vehicle_state(k, ax=1.0))
        assert isinstance(cmd, PlatformCommand)
        assert (cmd.frame, cmd.instance, cmd.algorithm, cmd.term) == (k, "study", "study", 3)
    assert cmd.pose.pitch == pytest.approx(StudyParams().pitch_gain * 1.0 / GRAVITY, rel=1e-3)  # gain · a_x / g
    assert feed(core, None, platform_state(pose=cmd.pose)) == []  # no new frame, no command


def test_a_repeated_frame_is_not_answered_twice_and_gaps_are_counted() -> None:
    core = make()
    feed(core, vehicle_state(0))
    feed(core, vehicle_state(1))
    assert feed(core, vehicle_state(1)) == []
    (cmd,) = feed(core, vehicle_state(5))
    assert cmd.frame == 5
    counters = core.counters.snapshot()
    assert counters["duplicate_frames"] == 1 and counters["frames_skipped"] == 3


@pytest.mark.parametrize("algorithm", ["study", "classical"])
def test_simulated_time_that_no_physics_makes_is_stepped_as_one_good_frame(algorithm: str) -> None:
    """Under the flood: a state 5e-324 s after the last, two frames on, made the per-frame dt
    0.0 (an underflow), and the next state without a good dt divided the classical tilt filter
    by it. Each bad step is counted and stepped as one frame of the last good length."""
    core = make(algorithm=algorithm)
    feed(core, vehicle_state(0))  # simulated time 0.0
    for state in (vehicle_state(2, sim_time=5e-324, ax=3.0), vehicle_state(3, sim_time=5e-324, ax=-3.0)):
        (cmd,) = feed(core, state)  # 5e-324 s over two frames, then no time at all
        assert all(math.isfinite(v) for v in (cmd.pose.pitch, cmd.pose.roll, cmd.pose.yaw))
    for k in range(4, 10):
        feed(core, vehicle_state(k))
    base = vehicle_state(9)
    hostile = [
        vehicle_state(11, sim_time=base.sim_time + 5e-324, ax=1e308),
        vehicle_state(12, sim_time=base.sim_time + 5e-324),  # no time at all since the last
        vehicle_state(13, sim_time=base.sim_time - 1.0),  # backwards
        vehicle_state(14, sim_time=math.nextafter(base.sim_time, math.inf)),
        vehicle_state(2**62, sim_time=base.sim_time + 0.1),  # 0.1 s over an absurd jump of frames
        vehicle_state(2**62 + 1, sim_time=base.sim_time + 0.1),
    ]
    for state in hostile:
        (cmd,) = feed(core, state)
        assert all(math.isfinite(v) for v in (cmd.pose.pitch, cmd.pose.roll, cmd.pose.yaw))
    assert core.counters.snapshot()["bad_frame_dt"] == 2 + len(hostile)
    assert core._dt == pytest.approx(DT)


def test_filters_run_on_simulated_time_so_a_skipped_frame_keeps_the_dynamics() -> None:
    every, skipping = make(algorithm="classical"), make(algorithm="classical")
    for k in range(0, 900):
        a = vehicle_state(k, ax=1.5)
        last_every = feed(every, a)[0]
        if k % 2 == 0:  # half the frames lost on the way
            last_skipping = feed(skipping, a)[0]
    assert last_skipping.pose.pitch == pytest.approx(last_every.pose.pitch, rel=2e-3)


def test_first_frame_primes_from_the_delivered_pose() -> None:
    core = make(algorithm="classical")
    delivered = Pose(pitch=math.radians(2.0), roll=math.radians(-4.0), yaw=math.radians(3.0))
    (cmd,) = feed(core, vehicle_state(0, ax=1.0), platform_state(pose=delivered))
    assert cmd.pose.pitch == pytest.approx(delivered.pitch, abs=math.radians(3.0) * DT * 1.01)
    assert cmd.pose.roll == pytest.approx(delivered.roll, abs=math.radians(3.0) * DT * 1.01)
    assert core.status_detail()["primed_from"]["source"] == "delivered"


def test_a_live_algorithm_switch_and_gain_change_are_bumpless() -> None:
    core = make()
    poses = []
    for k in range(200):
        poses.append(feed(core, vehicle_state(k, ax=1.2, ay=1.5, yaw_rate=0.1))[0].pose)
    changed = core.params.update({"algorithm": "classical", "classical": {"scale_x": 0.7}})
    core.params_changed(changed)
    for k in range(200, 400):
        poses.append(feed(core, vehicle_state(k, ax=1.2, ay=1.5, yaw_rate=0.1))[0].pose)
    changed = core.params.update({"classical": {"scale_x": 0.3}})
    core.params_changed(changed)
    for k in range(400, 600):
        (cmd,) = feed(core, vehicle_state(k, ax=1.2, ay=1.5, yaw_rate=0.1))
        poses.append(cmd.pose)
    assert cmd.algorithm == "classical"
    jumps = [
        max(abs(b.pitch - a.pitch), abs(b.roll - a.roll), abs(b.yaw - a.yaw)) for a, b in itertools.pairwise(poses)
    ]
    assert max(jumps[198:]) <= math.radians(3.0) * DT * 1.01  # across both changes: no step, tilt-rate pace
    assert core.counters.snapshot()["primes"] == 3


def test_term_change_alone_keeps_the_filters() -> None:
    core = make(algorithm="classical")
    for k in range(100):
        feed(core, vehicle_state(k, ax=1.0))
    algo = core.algo
    core.params_changed(core.params.update({"term": 7}))
    (cmd,) = feed(core, vehicle_state(100, ax=1.0))
    assert core.algo is algo and cmd.term == 7


def test_prime_control_uses_the_delivered_pose_or_a_given_one() -> None:
    core = make()
    with pytest.raises(ControlError, match="no platform_state"):
        core.control("prime", {}, 0)
    feed(core, vehicle_state(0), platform_state(pose=Pose(pitch=0.0, roll=0.0, yaw=0.0)))
    given = {"pitch": 0.05, "roll": -0.02, "yaw": 0.1}
    result = core.control("prime", {"pose": given}, 0)
    assert result["source"] == "given" and result["frame"] == 0
    (cmd,) = feed(core, vehicle_state(1))
    assert cmd.pose.pitch == pytest.approx(0.05, abs=math.radians(2.0) * DT * 1.01)
    assert cmd.pose.yaw == pytest.approx(0.1, abs=math.radians(1.0) * DT * 1.01)
    assert core.control("prime", {}, 0)["source"] == "delivered"
    for bad in ({"pose": {"pitch": 0.1}}, {"pose": {"pitch": "x", "roll": 0, "yaw": 0}}, {"pose": [1, 2, 3]}):
        with pytest.raises(ControlError):
            core.control("prime", bad, 0)
    with pytest.raises(ControlError, match="cueing knows prime"):
        core.control("nope", {}, 0)


def test_status_detail_names_algorithm_frames_and_last_pose() -> None:
    core = make(algorithm="classical")
    for k in range(10):
        feed(core, vehicle_state(k, ay=1.0))
    detail = core.status_detail()
    assert detail["algorithm"] == "classical" and detail["frames"] == 10 and detail["last_frame"] == 9
    assert detail["last_pose"]["roll"] > 0 and "tilt" in detail["internal"]
    assert detail["last_pose_deg"]["roll"] == pytest.approx(math.degrees(detail["last_pose"]["roll"]))


def test_a_labs_plugin_loads_by_module_path_with_its_own_parameters() -> None:
    core = make(algorithm="tests.cueing.lab_plugin:PitchOnly", plugin={"gain": 0.5})
    (first,) = feed(core, vehicle_state(0, ax=1.0))
    assert first.pose.pitch == pytest.approx(0.0, abs=math.radians(2.0) * DT * 1.01)  # primed at the zero pose
    for k in range(1, 900):
        (cmd,) = feed(core, vehicle_state(k, ax=1.0))
    assert cmd.algorithm == "pitch_only" and cmd.pose.pitch == pytest.approx(0.5 / GRAVITY, abs=1e-4)
    with pytest.raises(ConfigError, match=r"plugin\.gain"):
        CueingParams.from_mapping({"algorithm": "tests.cueing.lab_plugin:PitchOnly", "plugin": {"gain": 5}})


def test_bad_parameters_are_refused_with_the_key() -> None:
    for values, words in (
        ({"algorithm": "mpc"}, "algorithm: no cueing algorithm named 'mpc'"),
        ({"study": {"pitch_gian": 0.3}}, "study.pitch_gian: unknown parameter"),
        ({"classical": {"tilt_rate_limit_deg_s": 0.0}}, "classical.tilt_rate_limit_deg_s"),
        ({"knee": 1.0}, "knee"),
        ({"term": -1}, "term"),
    ):
        with pytest.raises(ConfigError, match=words):
            CueingParams.from_mapping(values)
    core = make()
    with pytest.raises(ConfigError):
        core.params.update({"study": {"yaw_gain": "lots"}})
    assert core.p.study == {}  # all or nothing


class NanCueing(StudyCueing):
    """A broken plugin: a NaN pitch every frame."""

    def step(self, state: VehicleState, dt: float) -> Pose:
        return Pose(pitch=float("nan"), roll=0.0, yaw=0.0)


def test_non_finite_poses_from_a_plugin_never_reach_the_platform() -> None:
    core = make()
    feed(core, vehicle_state(0))
    core.algo = NanCueing(StudyParams(), core.p.limits())
    (cmd,) = feed(core, vehicle_state(1))
    assert cmd.pose == Pose(pitch=0.0, roll=0.0, yaw=0.0)
    assert core.counters.snapshot()["nonfinite_poses"] == 1 and "non-finite" in core.last_error


def test_the_service_is_registered() -> None:
    assert load_core_class("cueing") is CueingService
