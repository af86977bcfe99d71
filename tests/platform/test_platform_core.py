import math
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from drivesim.services.platform import smc3
from drivesim.services.platform.core import (
    MOVING_MODES,
    FaultCode,
    Mode,
    Reason,
    Refusal,
    SafetyController,
)
from drivesim.services.platform.kinematics import SeatPose, counts_to_pose, pose_to_counts
from tests.platform.platform_sim import CFG, MS, TICK, Rig, check_frames, contiguous_runs, sine


def test_boots_silent_and_needs_arm_and_one_second_of_stream():
    rig = Rig()
    rig.run(2.0, sine())  # a live publisher but nobody armed
    assert rig.safety.mode is Mode.SILENT and rig.plant.frames == []
    arm_ns = rig.now
    assert rig.safety.arm(rig.now) is None
    rig.run(0.5)  # armed, but no stream
    assert rig.safety.mode is Mode.ARMING and rig.plant.frames == []
    stream_start = rig.now + TICK
    rig.run(2.0, sine())
    first_frame_ns = rig.plant.frames[0][0]
    assert first_frame_ns - stream_start >= 1_000 * MS and first_frame_ns > arm_ns
    assert [t.reason for t in rig.transitions] == [
        Reason.BOOT,
        Reason.ARM_REQUESTED,
        Reason.STREAM_STEADY,
    ] + ([Reason.SOFT_START_DONE] if rig.safety.mode is Mode.ACTIVE else [])


def test_arm_refused_without_feedback_or_known_firmware():
    core = SafetyController(now_ns=0)
    assert core.arm(MS) is Refusal.FIRMWARE_UNKNOWN
    core.feed_serial(MS, smc3.encode_frame("v", 0, 70))
    assert core.arm(MS) is Refusal.FIRMWARE_UNKNOWN  # one answer could be a corrupt byte
    core.feed_serial(MS, smc3.encode_frame("v", 0, 70))
    assert core.arm(MS) is Refusal.NO_FEEDBACK
    wrong = SafetyController(now_ns=0)
    wrong.feed_serial(MS, smc3.encode_frame("v", 0, 69) * 2)
    assert wrong.arm(MS) is Refusal.FIRMWARE_UNKNOWN
    assert core.mode is Mode.SILENT and wrong.mode is Mode.SILENT


def test_soft_start_from_tilted_seat_is_bumpless_and_below_perception():
    tilted = SeatPose(math.radians(-3.0), math.radians(5.0), math.radians(-6.0))
    rig = Rig(initial_pose=tilted)  # a restarted service, seat left tilted
    rig.run(0.2)
    rig.safety.arm(rig.now)
    rig.run(1.2, lambda t: (0.0, 0.0, 0.0))
    assert rig.safety.mode is Mode.SOFT_START
    first = counts_to_pose(rig.plant.frames[0][1], CFG.kinematics)
    assert max(abs(a - b) for a, b in zip(first, tilted, strict=True)) < math.radians(0.5)
    rig.run(6.0, lambda t: (0.0, 0.0, 0.0))
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)
    assert rig.safety.mode is Mode.ACTIVE


def test_watchdog_parks_within_120_ms_and_latches_until_rearm():
    rig = Rig()
    rig.engage(sine())
    rig.run(1.0, sine())
    last_cmd = rig.now
    rig.run(3.0)  # upstream dies
    park = next(t for t in rig.transitions if t.reason is Reason.WATCHDOG)
    assert park.new is Mode.PARKING and park.time_ns - last_cmd <= 110 * MS
    first_park_frame = next(t for t, _ in rig.plant.frames if t > park.time_ns - 1)
    assert first_park_frame - last_cmd <= 120 * MS
    assert rig.safety.mode is Mode.PARKED
    frames_before = len(rig.plant.frames)
    rig.run(2.0, sine())  # the stream returns: no automatic resume
    assert rig.safety.mode is Mode.PARKED and len(rig.plant.frames) == frames_before
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)
    assert rig.safety.limited_pose == SeatPose(0.0, 0.0, 0.0)


def test_disarm_parks_at_normal_rate():
    rig = Rig()
    rig.engage(lambda t: (math.radians(5.0), 0.0, 0.0))
    rig.run(1.0, lambda t: (math.radians(5.0), 0.0, 0.0))
    rig.safety.disarm(rig.now)
    start = len(rig.plant.frames)
    rig.run(8.0, lambda t: (math.radians(5.0), 0.0, 0.0))
    assert rig.safety.mode is Mode.PARKED
    # After the limiter's pipeline flushes (≈ 0.2 s), parking runs below 3°/s.
    check_frames(rig.plant.frames[start + 25 :], CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)


def test_a_firmware_target_never_sent_is_a_fault():
    # No checksum on the wire: a read-back target that matches nothing sent in the last 200 ms
    # means the controller holds a corrupted or misrouted frame.
    rig = Rig()
    rig.engage(sine())
    rig.run(1.0, sine())
    assert rig.safety.mode is Mode.ACTIVE
    rig.plant.target_offset["B"] = 16 * 4  # 16 read-back steps of 4 counts: beyond the 12 allowed
    start = rig.now
    rig.run(1.0, sine())
    assert rig.safety.mode is Mode.FAULT
    fault = next(t for t in rig.transitions if t.new is Mode.FAULT)
    assert fault.reason is Reason.TARGET_MISMATCH and "motor B" in fault.detail
    waited_s = (fault.time_ns - start) / 1e9
    assert CFG.target_mismatch_time_s < waited_s <= CFG.target_mismatch_time_s + 3 * CFG.feedback_poll_period_s


def test_a_firmware_still_holding_a_recent_frame_is_no_fault():
    # A controller a few frames behind holds a target we did send, if not the newest.
    rig = Rig()
    rig.plant.report_lag = 12  # ≈ 60 ms of frames behind
    rig.engage(sine())
    rig.run(3.0, sine(6.0, 0.5))
    assert rig.safety.mode is Mode.ACTIVE
    assert not any(t.reason is Reason.TARGET_MISMATCH for t in rig.transitions)


@pytest.mark.parametrize("late_ms", [50, 100, 160])
def test_a_controller_that_gets_its_frames_late_is_not_taken_for_a_motor_without_power(late_ms: int) -> None:
    # The serial path late by up to 160 ms (inside the 200 ms the mismatch check allows): a starved
    # host, or the pty's kworker under a flood. The firmware holds, reports and drives to a target
    # that old while the cue moves fast; its motors follow that target. Neither the tracking check
    # nor the motor-power check may read the late delivery as a motor that fails to follow (judged
    # against our last write, the motor-power check did from 100 ms on).
    late_frames = round(late_ms / 1000 / CFG.limits.frame_period_s)
    rig = Rig()
    rig.plant.report_lag = late_frames
    rig.engage(sine())
    rig.run(4.0, sine(6.0, 1.0))
    faults = [(t.reason, t.detail) for t in rig.transitions if t.new is Mode.FAULT]
    assert not faults and rig.safety.mode is Mode.ACTIVE, faults


@pytest.mark.parametrize("stall_ms", [60, 120, 180])
def test_answers_that_come_bunched_after_a_stalled_serial_path_are_not_a_motor_without_power(stall_ms: int) -> None:
    # The serial path stalls both ways for up to 180 ms (shorter than the feedback timeout), every
    # 0.4 s, while the cue moves fast: as the flood did to the emulator's pty. The answers then come
    # together, each with the position the firmware had before its loop caught up. Read as the
    # present, they set a stale reference for the motor-power check (the old core latched
    # motor_power_lost here).
    rig = Rig()
    rig.plant.lag_s = 0.05  # the emulator's servo: a motor behind a fast cue by tens of counts
    rig.engage(sine())
    for _ in range(15):
        rig.run(0.4, sine(6.0, 1.0))
        rig.plant.stall_until_ns = rig.now + stall_ms * MS
    rig.run(0.4, sine(6.0, 1.0))
    faults = [(t.reason, t.detail) for t in rig.transitions if t.new is Mode.FAULT]
    assert not faults and rig.safety.mode is Mode.ACTIVE, faults
    assert rig.safety.stale_replies > 0  # the stalls did bunch the answers


def test_a_read_back_that_only_ever_comes_bunched_is_a_seat_that_cannot_be_watched() -> None:
    # The other side of the rule above: if every answer comes bunched (the serial path stalls for
    # 60 ms again and again), none is judged, so a motor without power could never be caught.
    # After the feedback timeout without a judged answer the seat is taken as unwatched: the
    # feedback_lost park (open loop), as for no read-back at all. Here the power is cut as well.
    rig = Rig()
    rig.plant.lag_s = 0.05
    rig.engage(sine())
    rig.plant.stuck = {"A", "B", "C"}
    cut = rig.now
    while rig.now - cut < 1000 * MS and rig.safety.mode is Mode.ACTIVE:
        if rig.plant.stall_until_ns is None:
            rig.plant.stall_until_ns = rig.now + 60 * MS
        rig.run(0.005, sine(6.0, 1.0))
    rig.run(0.005, sine(6.0, 1.0))  # a transition made while reading comes out with the next step
    lost = [t for t in rig.transitions if t.reason is Reason.FEEDBACK_LOST]
    assert lost, [(t.reason, t.detail) for t in rig.transitions[-3:]]
    assert lost[0].time_ns - cut <= (CFG.feedback_timeout_s + 0.1) * 1e9, (lost[0].time_ns - cut) / 1e6


def test_a_motor_that_stops_following_is_caught_in_200_ms_and_held_where_it_stands():
    # A stuck motor looks to the host like one without power (the hardwired e-stop): the
    # firmware's target runs on while the motor stays. When it frees (power back), it must not
    # jump to the target it was last sent.
    rig = Rig()
    rig.engage(sine())
    rig.run(1.0, sine(6.0, 0.5))
    rig.plant.stuck.add("A")
    stuck_ns = rig.now
    rig.run(1.0, sine(6.0, 0.5))
    assert rig.safety.mode is Mode.FAULT
    fault = next(t for t in rig.transitions if t.new is Mode.FAULT)
    assert fault.reason is Reason.MOTOR_POWER_LOST and "motor A" in fault.detail
    assert fault.time_ns - stuck_ns <= 200 * MS, (fault.time_ns - stuck_ns) / MS
    stuck_at = rig.plant.positions["A"]
    assert abs(rig.plant.targets["A"] - stuck_at) <= 2  # the firmware now holds where it stands
    rig.plant.stuck.clear()  # the drive comes back
    rig.run(1.0, sine(6.0))
    assert abs(rig.plant.positions["A"] - stuck_at) <= 2
    assert rig.safety.mode is Mode.FAULT
    n = len(rig.plant.frames)
    rig.run(1.0, sine(6.0))
    assert len(rig.plant.frames) == n  # quiet while the firmware holds where the seat is
    assert rig.safety.arm(rig.now) is Refusal.FAULT_LATCHED
    assert rig.safety.reset(rig.now) is None and rig.safety.mode is Mode.SILENT


def test_serial_fault_latches_and_reconnect_does_not_move():
    rig = Rig()
    rig.engage(sine())
    rig.safety.link_fault(rig.now, "port gone")
    rig.plant.connected = False
    rig.run(0.5, sine())
    assert rig.safety.mode is Mode.FAULT and rig.outputs[-1].serial is None
    assert rig.safety.reset(rig.now) is Refusal.LINK_DOWN
    rig.safety.link_restored(rig.now)
    rig.plant.connected = True
    n = len(rig.plant.frames)
    rig.run(1.0, sine())
    assert rig.safety.mode is Mode.FAULT and len(rig.plant.frames) == n
    assert rig.safety.reset(rig.now) is None
    rig.run(1.0, sine())
    assert len(rig.plant.frames) == n and rig.safety.mode is Mode.SILENT


def test_disabled_motor_bit_faults_when_it_persists_but_one_corrupt_status_does_not():
    rig = Rig()
    rig.engage()
    # No checksum: one status reply with a disable bit may be a flipped byte; a real cutoff trip
    # latches in the firmware and shows in every reply after it.
    rig.safety.feed_serial(rig.now, smc3.encode_status_reply(1, 1, 0b010, 0))
    rig.run(0.2, lambda t: (0.0, 0.0, 0.0))
    assert rig.safety.mode is Mode.ACTIVE
    rig.safety.feed_serial(rig.now, smc3.encode_status_reply(1, 1, 0b010, 0) * 2)
    rig.tick()
    assert rig.safety.mode is Mode.FAULT and rig.transitions[-1].reason is Reason.MOTOR_DISABLED


def test_estop_stops_in_a_controlled_way_and_latches():
    rig = Rig()
    rig.engage(sine())
    rig.run(0.7, sine(8.0, 1.0))
    rig.safety.estop(rig.now)
    rig.run(1.0, sine(8.0, 1.0))
    assert rig.safety.mode is Mode.ESTOP
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)
    assert len(contiguous_runs(rig.plant.frames, 10 * MS)) == 1
    assert rig.safety.arm(rig.now) is Refusal.FAULT_LATCHED


@st.composite
def core_streams(draw):
    n = draw(st.integers(50, 400))
    items: list[tuple[list[float], int | None] | None] = []
    for _ in range(n):
        kind = draw(st.sampled_from(["good"] * 6 + ["none", "nasty", "seq"]))
        if kind == "none":
            items.append(None)
            continue
        pose = [draw(st.floats(-0.3, 0.3)) for _ in range(3)]
        seq = None
        if kind == "nasty":
            pose[draw(st.integers(0, 2))] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308]))
        elif kind == "seq":
            seq = draw(st.one_of(st.integers(-5, 5), st.just(2**70)))
        items.append((pose, seq))
    return items


@settings(max_examples=25, deadline=None)
@given(core_streams())
def test_core_frames_stay_in_envelope_for_any_stream(items):
    rig = Rig()
    rig.run(0.05)
    rig.safety.arm(rig.now)
    for _ in range(230):  # a clean second so the stream can arm
        rig.tick((0.0, 0.0, 0.0))
    for item in items:
        if item is None:
            rig.tick()
        else:
            rig.tick(item[0], seq=item[1])
    rig.run(0.5)
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)


class CoreMachine(RuleBasedStateMachine):
    """Arm / disarm / command / silence / fault / e-stop / reconnect / reset in any order."""

    def __init__(self):
        super().__init__()
        self.rig = Rig()
        self.rig.run(0.05)
        self.latched = False
        self.phase = 0.0

    def _ticks(self, n, with_commands):
        for _ in range(n):
            self.phase += 0.01
            pose = (0.05 * math.sin(self.phase), 0.08 * math.cos(self.phase), 0.05) if with_commands else None
            before = self.rig.safety.mode
            out = self.rig.tick(pose)
            self._check_output(before, out)

    def _check_output(self, before, out):
        targets = smc3.decode_targets(out.serial) if out.serial else []
        for tr in out.transitions:
            assert isinstance(tr.reason, Reason)
            if tr.old in (Mode.FAULT, Mode.ESTOP):
                assert tr.reason in (Reason.RESET, Reason.ESTOP, Reason.OPERATOR_PARK)
        moving = (
            before in MOVING_MODES
            or before in (Mode.FAULT, Mode.ESTOP)
            or any(t.new in (Mode.SOFT_START, Mode.PARKING) for t in out.transitions)
        )
        if targets and not moving:
            # A still seat gets only targets that hold it where it stands.
            for channel, count in targets:
                assert abs(count - self.rig.plant.positions[channel]) <= 2.5, (before, channel, count)

    @rule(n=st.integers(1, 120))
    def command(self, n):
        self._ticks(n, True)

    @rule(n=st.integers(1, 60))
    def silence(self, n):
        self._ticks(n, False)

    @rule()
    def arm(self):
        refusal = self.rig.safety.arm(self.rig.now)
        if self.latched:
            assert refusal is Refusal.FAULT_LATCHED

    @rule()
    def disarm(self):
        self.rig.safety.disarm(self.rig.now)

    @rule()
    def fault(self):
        self.rig.safety.link_fault(self.rig.now, "injected")
        self.rig.plant.connected = False
        self.latched = True

    @rule()
    def reconnect(self):
        self.rig.safety.link_restored(self.rig.now)
        self.rig.plant.connected = True

    @rule()
    def estop(self):
        self.rig.safety.estop(self.rig.now)
        self.latched = True

    @rule()
    def park(self):
        self.rig.safety.park(self.rig.now)

    @rule()
    def reset(self):
        if self.rig.safety.reset(self.rig.now) is None:
            self.latched = False

    @invariant()
    def latch_holds(self):
        if self.latched:
            # An operator park from a latched stop ends in that stop again (reset still needed).
            core = self.rig.safety
            assert core.mode in (Mode.FAULT, Mode.ESTOP) or (
                core.mode is Mode.PARKING and core._return_to is not None
            ), core.mode

    def teardown(self):
        check_frames(self.rig.plant.frames, CFG.limits, CFG.kinematics)


# R17 asks for >= 5000 sequences: DRIVESIM_R17_SEQUENCES=5000 by hand with --timeout=0 (pytest's 300 s
# timeout ends it otherwise; 2.5 min of CPU, 11 min at load 9-15); CI runs 60.
CoreMachine.TestCase.settings = settings(
    max_examples=int(os.environ.get("DRIVESIM_R17_SEQUENCES", "60")), stateful_step_count=30, deadline=None
)
test_core_state_machine = CoreMachine.TestCase


def test_every_refusal_tells_the_operator_what_to_do() -> None:
    from drivesim.services.platform.service import REFUSAL_HELP

    assert set(REFUSAL_HELP) == set(Refusal)
    assert all(len(text) > 10 for text in REFUSAL_HELP.values())


# -- holding where the seat is, and the way down (issue: safety against the real controller) --

CORNERS_DEG = [(p, r) for p in (-4.0, 6.0) for r in (-8.0, 8.0)] + [(6.0, 0.0), (-4.0, 0.0), (0.0, 8.5)]


def _tilt_and_hold(rig: Rig, pitch_deg: float, roll_deg: float) -> None:
    pose = (math.radians(pitch_deg), math.radians(roll_deg), math.radians(3.0))
    rig.engage(lambda t: (0.0, 0.0, 0.0))
    rig.run(1.5, lambda t: pose)
    assert rig.safety.mode is Mode.ACTIVE


def test_motor_power_cut_while_moving_is_caught_within_200_ms_and_power_back_moves_nothing():
    rig = Rig()
    rig.engage(sine())
    rig.run(1.0, sine(6.0, 0.5))
    rig.plant.stuck.update("ABC")  # the hardwired e-stop cuts motor power; read-back still answers
    cut_ns = rig.now
    rig.run(0.5, sine(6.0, 0.5))
    fault = next(t for t in rig.transitions if t.new is Mode.FAULT)
    assert fault.reason is Reason.MOTOR_POWER_LOST
    assert fault.time_ns - cut_ns <= 200 * MS, (fault.time_ns - cut_ns) / MS
    held = dict(rig.plant.positions)
    rig.run(0.5, sine(6.0, 0.5))
    rig.plant.stuck.clear()  # e-stop released: power back
    rig.run(2.0, sine(6.0, 0.5))
    for channel, position in held.items():
        assert abs(rig.plant.positions[channel] - position) <= 2.0, (channel, position, rig.plant.positions)
    assert rig.safety.mode is Mode.FAULT


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(CORNERS_DEG), st.sampled_from(["estop", "fault"]), st.booleans())
def test_from_fault_or_estop_the_operator_parks_below_3_deg_s_even_after_an_estop_mid_park(
    corner: tuple[float, float], stop: str, estop_mid_park: bool
) -> None:
    rig = Rig()
    _tilt_and_hold(rig, *corner)
    if stop == "estop":
        rig.safety.estop(rig.now)
    else:
        rig.safety._fault(rig.now, FaultCode.TARGET_MISMATCH, "injected")  # the firmware is not trusted
    rig.run(0.5)
    latched = rig.safety.mode
    assert latched in (Mode.FAULT, Mode.ESTOP)
    before = len(rig.plant.frames)
    assert rig.safety.park(rig.now) is None
    if estop_mid_park:
        rig.run(1.0)
        assert rig.safety.mode is Mode.PARKING
        rig.safety.estop(rig.now)
        rig.run(0.5)
        assert rig.safety.mode is Mode.ESTOP  # an e-stop during the park holds...
        latched = Mode.ESTOP
        check_frames(rig.plant.frames[before:], CFG.limits, CFG.kinematics)  # the stop: envelope limits
        before = len(rig.plant.frames)
        assert rig.safety.park(rig.now) is None  # ...and the operator can park again
    rig.run(5.0)
    assert rig.safety.mode is latched, rig.safety.mode  # down, and still latched: reset needed
    park_counts = pose_to_counts(SeatPose(0.0, 0.0, 0.0), CFG.kinematics)
    for m, count in zip(CFG.kinematics.motors, park_counts, strict=True):
        assert abs(rig.plant.positions[m.channel] - count) <= 1.0
    check_frames(rig.plant.frames[before:], CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)


def test_feedback_lost_while_moving_parks_open_loop_then_latches(monkeypatch: pytest.MonkeyPatch) -> None:
    # An overloaded host (or a starved controller) stops the read-back: holding a tilted seat in
    # FAULT is the worse answer; the link still writes, so the seat is parked, then latched.
    rig = Rig()
    _tilt_and_hold(rig, 5.0, 6.0)
    monkeypatch.setattr(rig.safety, "feed_serial", lambda now, data: None)
    rig.run(0.5, lambda t: (math.radians(5.0), math.radians(6.0), 0.0))
    parking = next(t for t in rig.transitions if t.new is Mode.PARKING)
    assert parking.reason is Reason.FEEDBACK_LOST
    rig.run(4.0, lambda t: (math.radians(5.0), math.radians(6.0), 0.0))
    assert rig.safety.mode is Mode.FAULT and rig.transitions[-1].reason is Reason.FEEDBACK_LOST
    park_counts = pose_to_counts(SeatPose(0.0, 0.0, 0.0), CFG.kinematics)
    assert tuple(rig.plant.targets[m.channel] for m in CFG.kinematics.motors) == park_counts


def test_a_corrupt_read_back_just_before_soft_start_does_not_move_its_origin():
    tilted = SeatPose(math.radians(2.0), math.radians(-3.0), 0.0)
    rig = Rig(initial_pose=tilted)
    rig.run(0.2)
    assert rig.safety.arm(rig.now) is None
    rig.run(0.98, lambda t: (0.0, 0.0, 0.0))
    # One reply with a wrong data byte (no checksum): motor A far from where it is.
    rig.safety.feed_serial(rig.now, smc3.encode_position_reply(1, 900, 900))
    rig.run(0.1, lambda t: (0.0, 0.0, 0.0))
    assert rig.safety.mode is Mode.SOFT_START and rig.safety.feedback_outliers == 1
    first = counts_to_pose(rig.plant.frames[0][1], CFG.kinematics)
    assert max(abs(a - b) for a, b in zip(first, tilted, strict=True)) < math.radians(0.3)


def test_after_a_controller_reset_the_first_target_is_the_measured_position():
    # A reopened port resets a stock UNO: it drives every motor towards 512. The first target
    # the host sends must hold the seat where it is measured, not resume anything.
    tilted = SeatPose(math.radians(4.0), math.radians(5.0), 0.0)
    rig = Rig(initial_pose=tilted)
    rig.run(0.3)
    rig.safety.link_fault(rig.now, "injected")
    rig.plant.connected = False
    rig.run(0.2)
    rig.plant.connected = True
    rig.plant.targets = {"A": 512, "B": 512, "C": 512}  # the reset's setup(): mid-travel
    rig.plant.target_history.append(dict(rig.plant.targets))
    n = len(rig.plant.frames)
    rig.safety.link_restored(rig.now)
    rig.run(0.5)
    assert len(rig.plant.frames) > n
    _, first = rig.plant.frames[n]
    for m, count in zip(CFG.kinematics.motors, first, strict=True):
        # The plant moved towards 512 until the hold landed; the hold is where it was then.
        assert abs(rig.plant.positions[m.channel] - count) <= 2.0
    assert rig.safety.mode is Mode.FAULT


def test_an_exception_in_the_loop_parks_and_latches():
    rig = Rig()
    _tilt_and_hold(rig, 4.0, 0.0)
    rig.safety.internal_error(rig.now, "step: ValueError: injected")
    rig.run(3.0, lambda t: (math.radians(4.0), 0.0, 0.0))
    reasons = [t.reason for t in rig.transitions[-2:]]
    assert reasons == [Reason.INTERNAL_ERROR, Reason.INTERNAL_ERROR]
    assert rig.safety.mode is Mode.FAULT
