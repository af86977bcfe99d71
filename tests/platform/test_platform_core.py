import math

from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule
from platform_sim import CFG, MS, TICK, Rig, check_frames, contiguous_runs, sine

from drivesim.services.platform import smc3
from drivesim.services.platform.core import (
    MOVING_MODES,
    Mode,
    PlatformCore,
    Reason,
    Refusal,
)
from drivesim.services.platform.kinematics import Pose, counts_to_pose


def test_boots_silent_and_needs_arm_and_one_second_of_stream():
    rig = Rig()
    rig.run(2.0, sine())  # a live publisher but nobody armed
    assert rig.core.mode is Mode.SILENT and rig.plant.frames == []
    arm_ns = rig.now
    assert rig.core.arm(rig.now) is None
    rig.run(0.5)  # armed, but no stream
    assert rig.core.mode is Mode.ARMING and rig.plant.frames == []
    stream_start = rig.now + TICK
    rig.run(2.0, sine())
    first_frame_ns = rig.plant.frames[0][0]
    assert first_frame_ns - stream_start >= 1_000 * MS and first_frame_ns > arm_ns
    assert [t.reason for t in rig.transitions] == [
        Reason.BOOT,
        Reason.ARM_REQUESTED,
        Reason.STREAM_STEADY,
    ] + ([Reason.SOFT_START_DONE] if rig.core.mode is Mode.ACTIVE else [])


def test_arm_refused_without_feedback_or_known_firmware():
    core = PlatformCore(now_ns=0)
    assert core.arm(MS) is Refusal.FIRMWARE_UNKNOWN
    core.feed_serial(MS, smc3.encode_frame("v", 0, 70))
    assert core.arm(MS) is Refusal.NO_FEEDBACK
    core.feed_serial(MS, smc3.encode_frame("v", 0, 69))
    assert core.arm(MS) is Refusal.FIRMWARE_UNKNOWN
    assert core.mode is Mode.SILENT


def test_soft_start_from_tilted_seat_is_bumpless_and_below_perception():
    tilted = Pose(math.radians(-3.0), math.radians(5.0), math.radians(-6.0))
    rig = Rig(initial_pose=tilted)  # a restarted service, seat left tilted
    rig.run(0.2)
    rig.core.arm(rig.now)
    rig.run(1.2, lambda t: (0.0, 0.0, 0.0))
    assert rig.core.mode is Mode.SOFT_START
    first = counts_to_pose(rig.plant.frames[0][1], CFG.kinematics)
    assert max(abs(a - b) for a, b in zip(first, tilted, strict=True)) < math.radians(0.5)
    rig.run(6.0, lambda t: (0.0, 0.0, 0.0))
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)
    assert rig.core.mode is Mode.ACTIVE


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
    assert rig.core.mode is Mode.PARKED
    frames_before = len(rig.plant.frames)
    rig.run(2.0, sine())  # the stream returns: no automatic resume
    assert rig.core.mode is Mode.PARKED and len(rig.plant.frames) == frames_before
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)
    assert rig.core.limited_pose == Pose(0.0, 0.0, 0.0)


def test_disarm_parks_at_normal_rate():
    rig = Rig()
    rig.engage(lambda t: (math.radians(5.0), 0.0, 0.0))
    rig.run(1.0, lambda t: (math.radians(5.0), 0.0, 0.0))
    rig.core.disarm(rig.now)
    start = len(rig.plant.frames)
    rig.run(8.0, lambda t: (math.radians(5.0), 0.0, 0.0))
    assert rig.core.mode is Mode.PARKED
    # After the limiter's pipeline flushes (≈ 0.2 s), parking runs below 3°/s.
    check_frames(rig.plant.frames[start + 25 :], CFG.limits, CFG.kinematics, rate_deg_s=3.0, accel_deg_s2=10.0)


def test_a_firmware_target_never_sent_is_a_fault():
    # No checksum on the wire: a read-back target that matches nothing sent in the last 200 ms
    # means the controller holds a corrupted or misrouted frame.
    rig = Rig()
    rig.engage(sine())
    rig.run(1.0, sine())
    assert rig.core.mode is Mode.ACTIVE
    rig.plant.target_offset["B"] = 16 * 4  # 16 read-back steps of 4 counts: beyond the 12 allowed
    start = rig.now
    rig.run(1.0, sine())
    assert rig.core.mode is Mode.FAULT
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
    assert rig.core.mode is Mode.ACTIVE
    assert not any(t.reason is Reason.TARGET_MISMATCH for t in rig.transitions)


def test_stuck_motor_is_a_tracking_error_fault_that_latches():
    rig = Rig()
    rig.engage(sine())
    rig.plant.stuck.add("A")
    rig.run(3.0, sine(6.0, 0.5))
    assert rig.core.mode is Mode.FAULT
    assert any(t.reason is Reason.TRACKING_ERROR for t in rig.transitions)
    rig.plant.stuck.clear()
    rig.run(1.0, sine(6.0))
    assert rig.core.mode is Mode.FAULT
    n = len(rig.plant.frames)
    rig.run(1.0, sine(6.0))
    assert len(rig.plant.frames) == n  # quiet after the controlled stop
    assert rig.core.arm(rig.now) is Refusal.FAULT_LATCHED
    assert rig.core.reset(rig.now) is None and rig.core.mode is Mode.SILENT
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)


def test_serial_fault_latches_and_reconnect_does_not_move():
    rig = Rig()
    rig.engage(sine())
    rig.core.link_fault(rig.now, "port gone")
    rig.plant.connected = False
    rig.run(0.5, sine())
    assert rig.core.mode is Mode.FAULT and rig.outputs[-1].serial is None
    assert rig.core.reset(rig.now) is Refusal.LINK_DOWN
    rig.core.link_restored(rig.now)
    rig.plant.connected = True
    n = len(rig.plant.frames)
    rig.run(1.0, sine())
    assert rig.core.mode is Mode.FAULT and len(rig.plant.frames) == n
    assert rig.core.reset(rig.now) is None
    rig.run(1.0, sine())
    assert len(rig.plant.frames) == n and rig.core.mode is Mode.SILENT


def test_disabled_motor_bit_faults():
    rig = Rig()
    rig.engage()
    rig.core.feed_serial(rig.now, smc3.encode_status_reply(1, 1, 0b010, 0))
    rig.tick()
    assert rig.core.mode is Mode.FAULT and rig.transitions[-1].reason is Reason.MOTOR_DISABLED


def test_estop_stops_in_a_controlled_way_and_latches():
    rig = Rig()
    rig.engage(sine())
    rig.run(0.7, sine(8.0, 1.0))
    rig.core.estop(rig.now)
    rig.run(1.0, sine(8.0, 1.0))
    assert rig.core.mode is Mode.ESTOP
    check_frames(rig.plant.frames, CFG.limits, CFG.kinematics)
    assert len(contiguous_runs(rig.plant.frames, 10 * MS)) == 1
    assert rig.core.arm(rig.now) is Refusal.FAULT_LATCHED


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
    rig.core.arm(rig.now)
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
            before = self.rig.core.mode
            out = self.rig.tick(pose)
            self._check_output(before, out)

    def _check_output(self, before, out):
        targets = smc3.decode_targets(out.serial) if out.serial else []
        for tr in out.transitions:
            assert isinstance(tr.reason, Reason)
            if tr.old in (Mode.FAULT, Mode.ESTOP):
                assert tr.reason in (Reason.RESET, Reason.ESTOP)
        if targets:
            assert (
                before in MOVING_MODES
                or before in (Mode.FAULT, Mode.ESTOP)
                or any(t.new is Mode.SOFT_START for t in out.transitions)
            ), before

    @rule(n=st.integers(1, 120))
    def command(self, n):
        self._ticks(n, True)

    @rule(n=st.integers(1, 60))
    def silence(self, n):
        self._ticks(n, False)

    @rule()
    def arm(self):
        refusal = self.rig.core.arm(self.rig.now)
        if self.latched:
            assert refusal is Refusal.FAULT_LATCHED

    @rule()
    def disarm(self):
        self.rig.core.disarm(self.rig.now)

    @rule()
    def fault(self):
        self.rig.core.link_fault(self.rig.now, "injected")
        self.rig.plant.connected = False
        self.latched = True

    @rule()
    def reconnect(self):
        self.rig.core.link_restored(self.rig.now)
        self.rig.plant.connected = True

    @rule()
    def estop(self):
        self.rig.core.estop(self.rig.now)
        self.latched = True

    @rule()
    def reset(self):
        if self.rig.core.reset(self.rig.now) is None:
            self.latched = False

    @invariant()
    def latch_holds(self):
        if self.latched:
            assert self.rig.core.mode in (Mode.FAULT, Mode.ESTOP)

    def teardown(self):
        check_frames(self.rig.plant.frames, CFG.limits, CFG.kinematics)


CoreMachine.TestCase.settings = settings(max_examples=60, stateful_step_count=30, deadline=None)
test_core_state_machine = CoreMachine.TestCase


def test_every_refusal_tells_the_operator_what_to_do() -> None:
    from drivesim.services.platform.service import REFUSAL_HELP

    assert set(REFUSAL_HELP) == set(Refusal)
    assert all(len(text) > 10 for text in REFUSAL_HELP.values())
