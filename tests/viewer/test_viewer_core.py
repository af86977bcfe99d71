"""The viewer's logic on its own: no server, no bus, no clock; each step is fed what a shell would
have gathered (frames, page reports, events, call results) and gives back what it would publish,
call and show."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings

from drivesim.common.messages import (
    ExperimentPhaseKind,
    OperatorAction,
    PhysicsEvent,
    PhysicsEventKind,
    PlatformEvent,
    PlatformMode,
    Pose,
)
from drivesim.common.runtime import CallResult, ControlError
from drivesim.common.ssq_items import SSQ_ITEMS
from drivesim.common.world.vehicle import GRAVITY
from drivesim.services.viewer.core import ACTIONS, DrawnReport, ViewerCore, ViewerInputs
from tests.cueing.states import vehicle_state
from tests.lsl.session import experiment_state
from tests.support.grid import assert_n_ticks, assert_on_grid, drive, lateness
from tests.support.messages import all_of, platform_state

PERIOD_NS = 100_000_000  # the core below runs at 10 Hz


def make_core() -> ViewerCore:
    core = ViewerCore(scene_rate_hz=10.0, plot_window_s=2.0, platform="rig-a", experiment="exp-b")
    core.start(0)
    return core


def test_an_action_becomes_a_call_and_its_answer_a_recorded_outcome() -> None:
    core = make_core()
    core.request_action("arm", {"why": "test"}, "page-1", requested_ns=123)
    core.request_action("park", {}, "page-1", requested_ns=124)
    core.request_action("fly", {}, "page-2", requested_ns=125)
    first = core.step(0, ViewerInputs())
    arm, park = core.take_calls()
    assert (arm.service, arm.instance, arm.op, arm.args) == ("platform", "rig-a", "arm", {"why": "test"})
    assert (park.service, park.instance, park.op) == ("platform", "rig-a", "disarm")
    # The unknown action is refused at once, recorded, and never sent.
    [(key, unknown)] = first.messages
    assert key == "actions" and isinstance(unknown, OperatorAction)
    assert unknown.action == "fly" and not unknown.ok and not unknown.answered and "unknown action" in unknown.error
    assert [n.ok for n in first.notices] == [False]
    results = [
        CallResult(park, ok=False, answered=True, error="not armed"),
        CallResult(arm, ok=True, answered=True),
    ]
    later = core.step(1, ViewerInputs(call_results=results))  # not due: answers are still taken
    recorded = all_of(OperatorAction, (m for _, m in later.messages))
    assert [(m.action, m.ok, m.answered, m.error, m.requested_ns) for m in recorded] == [
        ("park", False, True, "not armed", 124),
        ("arm", True, True, "", 123),
    ]
    assert all(m.client == "page-1" and m.service == "platform" and m.instance == "rig-a" for m in recorded)
    assert [(n.title, n.ok) for n in later.notices] == [("PARK", False), ("ARM", True)]
    # An answer to nothing the core asked is ignored.
    assert core.step(2, ViewerInputs(call_results=[CallResult(arm, ok=True, answered=True)])).messages == []


def test_the_action_control_sends_at_once_and_refuses_unknown_names() -> None:
    core = make_core()
    assert core.control("action", {"name": "experiment_start", "client": "bus"}, 7) == {"queued": "experiment_start"}
    [call] = core.take_calls()
    assert (call.service, call.instance, call.op) == ("experiment", "exp-b", ACTIONS["experiment_start"][1])
    with pytest.raises(ControlError):
        core.control("action", {"name": "fly"}, 7)
    with pytest.raises(ControlError):
        core.control("action", {"name": "arm", "args": [1]}, 7)
    with pytest.raises(ControlError):
        core.control("urls", {}, 7)  # the shell's, not the core's
    assert core.take_calls() == []


def test_the_snapshot_comes_at_the_core_rate_and_only_with_a_page_open() -> None:
    core = make_core()
    pitch, roll = 0.05, -0.03
    seat = platform_state(pose=Pose(pitch=pitch, roll=roll, yaw=0.0))
    car = vehicle_state(frame=9, fx=1.5, fy=-0.5, speed=21.0)
    shown = core.step(0, ViewerInputs(vehicle=car, platform_states=[seat], operator_open=True, driver_url="u"))
    snap = shown.snapshot
    assert snap is not None and snap.vehicle == car and snap.platform == seat
    assert list(snap.plot_t) == [car.sim_time] and list(snap.plot["speed"]) == [21.0]
    assert snap.plot["fx_cue"][0] == pytest.approx(GRAVITY * math.sin(pitch))
    assert snap.plot["fy_cue"][0] == pytest.approx(GRAVITY * math.sin(roll))
    assert "1 page" not in snap.driver and "at u" in snap.driver
    assert core.step(PERIOD_NS // 2, ViewerInputs(operator_open=True)).snapshot is None  # not due yet
    assert not core.due(PERIOD_NS // 2) and core.due(PERIOD_NS)
    assert core.next_wakeup_ns() == PERIOD_NS
    assert core.step(PERIOD_NS, ViewerInputs(operator_open=False)).snapshot is None  # no page: no scene work
    again = core.step(2 * PERIOD_NS, ViewerInputs(operator_open=True)).snapshot
    assert again is not None and again.vehicle == car and len(again.plot_t) == 3  # the newest is kept
    core.forget_frames()  # the last page closed
    empty = core.step(3 * PERIOD_NS, ViewerInputs(operator_open=True)).snapshot
    assert empty is not None and empty.vehicle is None and len(empty.plot_t) == 0


def test_events_between_due_steps_are_kept_for_the_page() -> None:
    core = make_core()
    core.step(0, ViewerInputs())
    lap = PhysicsEvent(kind=PhysicsEventKind.LAP, sim_time=200.0, lap=1, lap_time=199.5, frame=18_000)
    fault = PlatformEvent(from_mode=PlatformMode.ACTIVE, to_mode=PlatformMode.PARKING, reason="operator", frame=1)
    core.step(PERIOD_NS // 3, ViewerInputs(physics_events=[lap], platform_events=[fault]))  # not due
    snap = core.step(PERIOD_NS, ViewerInputs(operator_open=True)).snapshot
    assert snap is not None
    assert snap.events == ("lap at frame 18000 (lap 1, 199.5 s)", "platform active → parking (operator)")


def test_the_headset_overlay_follows_the_questionnaire_and_counts_resets() -> None:
    core = make_core()
    first = core.step(0, ViewerInputs()).study
    assert first is not None and first["ssq"] == "" and first["resets"] == 0 and not first["end"]
    assert core.step(PERIOD_NS, ViewerInputs()).study is None  # unchanged: nothing new to offer
    asking = experiment_state(1, waiting_for="ssq", ssq_item=3)
    study = core.step(2 * PERIOD_NS, ViewerInputs(experiment=asking)).study
    assert study is not None and study["ssq"] == SSQ_ITEMS[2] and study["item"] == 3
    reset = PhysicsEvent(kind=PhysicsEventKind.RESET, sim_time=1.0, lap=0, frame=90)
    study = core.step(3 * PERIOD_NS, ViewerInputs(experiment=asking, physics_events=[reset])).study
    assert study is not None and study["resets"] == 1
    done = dataclasses.replace(asking, kind=ExperimentPhaseKind.FINISHED, waiting_for="")
    study = core.step(4 * PERIOD_NS, ViewerInputs(experiment=done)).study
    assert study is not None and study["end"] and study["ssq"] == ""


def test_a_drawn_frame_is_measured_against_the_seat_write_log() -> None:
    core = make_core()
    written = [
        dataclasses.replace(platform_state(), command_frame=f, write_stamp_ns=1_000_000 * f) for f in (10, 11, 12, 13)
    ]
    drawn = DrawnReport(frame=11, drawn_ns=12_500_000, received_ns=0, client=0)
    core.step(0, ViewerInputs(wall_ns=14_000_000, platform_states=written, drawn=[drawn]))
    skew = core.status_detail()["skew"]
    # At 12.5 ms the seat had last been written frame 12: the picture is one frame behind it,
    # 1.5 ms after frame 11 itself was written.
    assert skew["samples"] == 1 and skew["frames_p50"] == 1 and skew["ms_p50"] == pytest.approx(1.5)


def test_cueing_instances_are_the_live_ones_and_the_one_the_platform_follows() -> None:
    core = make_core()
    core.cueing_alive("a", True)
    core.cueing_alive("b", True)
    core.cueing_alive("a", False)
    following = dataclasses.replace(platform_state(), active_source="c")
    core.step(0, ViewerInputs(platform_states=[following]))
    assert core.cueing_instances() == ("b", "c") and core.status_detail()["cueing_instances"] == ["b"]


def _scene_updates(late_ns: list[int]) -> tuple[list[int], list[int]]:
    core = make_core()

    def updated(now: int) -> bool:
        return core.step(now, ViewerInputs(operator_open=True)).snapshot is not None

    return drive(lambda _now: core.next_wakeup_ns(), updated, 0, late_ns)


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD_NS, stalls=False))
def test_the_scene_loop_keeps_its_grid_when_steps_come_late(late_ns: list[int]) -> None:
    steps, updates = _scene_updates(late_ns)
    assert_on_grid(0, PERIOD_NS, steps, updates)
    assert_n_ticks(0, PERIOD_NS, steps, updates)


@settings(max_examples=60, deadline=None)
@given(lateness(PERIOD_NS, stalls=True))
def test_after_a_stall_the_scene_is_not_updated_twice_in_a_row(late_ns: list[int]) -> None:
    steps, updates = _scene_updates(late_ns)
    assert_on_grid(0, PERIOD_NS, steps, updates)
