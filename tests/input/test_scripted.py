"""The scripted driver: laps of the study track in the left lane, in lockstep with physics,
and its repeatable imperfections."""

from __future__ import annotations

import math

import pytest

from drivesim.common.bus import Received
from drivesim.common.messages import Controls
from drivesim.common.runtime import Inbox
from drivesim.services.input.service import InputParams, InputService
from drivesim.services.physics.core import PhysicsCore, PhysicsEvent, PhysicsState
from drivesim.services.physics.service import state_message, vehicle_controls

DT = 1 / 90


def drive(
    params: InputParams, frames: int, stop_after_laps: int | None = None
) -> tuple[PhysicsCore, list[tuple[Controls, PhysicsState]], list[PhysicsEvent]]:
    """Physics and the input core in lockstep (one input step per physics frame, no Zenoh)."""
    physics = PhysicsCore()
    core = InputService(params)
    core.start(0)
    inbox = Inbox()
    state, now_ns = physics.state, 0
    trace: list[tuple[Controls, PhysicsState]] = []
    events: list[PhysicsEvent] = []
    for _ in range(frames):
        inbox.put_latest("state", Received(state_message(state), "k", now_ns, 0))
        out = core.step(now_ns, inbox)
        inbox.clear_step()
        controls = out[0][1]
        assert isinstance(controls, Controls)
        result = physics.step(vehicle_controls(controls), DT)
        state = result.state
        events += result.events
        trace.append((controls, state))
        now_ns += round(DT * 1e9)
        if state.crashed or (stop_after_laps is not None and state.lap >= stop_after_laps):
            break
    return physics, trace, events


def test_two_full_laps_in_the_left_lane_without_crashing() -> None:
    physics, trace, events = drive(InputParams(), frames=int(600 / DT), stop_after_laps=2)
    state = trace[-1][1]
    laps = [e for e in events if e.kind == "lap"]
    assert not state.crashed
    assert [e.lap for e in laps] == [1, 2] and all(e.detail["full_lap"] for e in laps)
    assert state.sim_time > 2 * physics.track.length / 30.0
    centre = physics.track.lane_centre_offset(0)
    settled = [s for _, s in trace if s.sim_time > 15.0]
    assert all(s.lane == 0 and s.on_road for s in settled)
    assert max(abs(s.lateral_offset - centre) for s in settled) < 1.5
    # The pedals went through the low-pass: filtered lags raw.
    assert any(abs(c.throttle - c.throttle_raw) > 0.01 for c, _ in trace)
    assert all(c.source == "scripted" and c.fault == "" for c, _ in trace)


def test_noise_and_lag_are_repeatable_from_the_seed() -> None:
    style = {"script_steering_noise_deg": 3.0, "script_reaction_lag_s": 0.2, "script_seed": 5}
    _, a, _ = drive(InputParams.from_mapping(style), frames=900)
    _, b, _ = drive(InputParams.from_mapping(style), frames=900)
    _, c, _ = drive(InputParams.from_mapping({**style, "script_seed": 6}), frames=900)
    steer = [x.steering_wheel_angle for x, _ in a]
    assert steer == [x.steering_wheel_angle for x, _ in b]
    assert steer != [x.steering_wheel_angle for x, _ in c]
    # The lag: for the first 0.2 s the driver has not acted yet (brake held, no throttle).
    lag_frames = int(0.2 / DT)
    assert all(x.throttle_raw == 0.0 and x.brake_raw == 1.0 for x, _ in a[: lag_frames - 1])
    assert any(x.throttle_raw > 0.0 for x, _ in a[lag_frames + 1 : lag_frames + 10])
    # The noise sits on top of the clean steering with about the set standard deviation (the
    # first 3 s, before the two runs' trajectories drift apart).
    _, clean, _ = drive(InputParams.from_mapping({**style, "script_steering_noise_deg": 0.0}), frames=270)
    diffs = [x.steering_wheel_angle - y.steering_wheel_angle for (x, _), (y, _) in zip(a, clean, strict=False)]
    rms_deg = math.degrees(math.sqrt(sum(d * d for d in diffs[lag_frames:]) / len(diffs[lag_frames:])))
    assert 1.0 < rms_deg < 6.0


def test_no_vehicle_state_means_neutral_controls_with_a_fault() -> None:
    core = InputService(InputParams())
    core.start(0)
    c = core.step(0, Inbox())[0][1]
    assert isinstance(c, Controls)
    assert (c.throttle, c.brake) == (0.0, 1.0) and "no vehicle_state" in c.fault
    # Seen once, then gone for longer than state_timeout_s: neutral again.
    inbox = Inbox()
    inbox.put_latest("state", Received(state_message(PhysicsCore().state), "k", 1_000, 0))
    c = core.step(1_000, inbox)[0][1]
    assert isinstance(c, Controls) and c.fault == ""
    c = core.step(int(0.6e9), Inbox())[0][1]
    assert isinstance(c, Controls) and c.fault != "" and c.brake == 1.0


def test_own_timer_runs_at_rate_hz() -> None:
    core = InputService(InputParams.from_mapping({"rate_hz": 200.0}))
    core.start(1_000)
    assert core.next_wakeup_ns(1_000) == 1_000
    core.step(1_000, Inbox())
    assert core.next_wakeup_ns(1_000) == 1_000 + 5_000_000
    core.step(100_000_000, Inbox())  # a stall: skip ahead, do not burst
    wake = core.next_wakeup_ns(100_000_000)
    assert wake is not None and 100_000_000 < wake <= 105_000_000


@pytest.mark.parametrize("lane", [1, 3])
def test_other_lanes_can_be_chosen(lane: int) -> None:
    _, trace, _ = drive(InputParams.from_mapping({"script_lane": lane}), frames=int(40 / DT))
    late = [s for _, s in trace if s.sim_time > 20.0]
    assert late and all(s.lane == lane for s in late)


def _run_with_frames(sleep_through: bool) -> tuple[int, list[tuple[int, str, str]]]:
    """1.5 s of 90 Hz frames, then 0.5 s without, as the shell's loop runs the core: a step at
    each frame and at each of the core's wake-ups. (steps taken, every output with its time)

    ``sleep_through=False``: the core woken at every tick of its own grid, as before it slept
    through the ticks that would do nothing."""
    core = InputService(InputParams.from_mapping({"rate_hz": 120.0}))
    core.start(0)
    frame_ns = round(1e9 / 90.0)
    frames = [k * frame_ns for k in range(1, round(1.5 * 90))]
    state = state_message(PhysicsCore().state)
    outputs: list[tuple[int, str, str]] = []
    steps = now = 0
    while now < 2_000_000_000:
        wake = core.next_wakeup_ns(now) if sleep_through else core.next_tick_ns()
        assert wake is not None
        inbox = Inbox()
        if frames and frames[0] <= wake:
            now = frames.pop(0)
            inbox.put_latest("state", Received(state, "k", now, 0))
        else:
            now = max(now, wake)
        steps += 1
        outputs += [(now, name, repr(msg)) for name, msg in core.step(now, inbox)]
    return steps, outputs


def test_with_physics_running_the_own_timer_sleeps_through_ticks_that_would_do_nothing() -> None:
    """Every output the same, at the same times, as with a step at every own tick; far fewer steps."""
    slept_steps, slept = _run_with_frames(sleep_through=True)
    ticked_steps, ticked = _run_with_frames(sleep_through=False)
    assert slept == ticked
    assert any(name == "feedback" for _, name, _ in slept)  # the vibration went out while frames came
    assert any(t > 1_600_000_000 and name == "controls" for t, name, _ in slept)  # own timer after physics stopped
    assert slept_steps < 0.7 * ticked_steps
