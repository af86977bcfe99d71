"""SafetyController: the platform's pure safety core — mode machine, watchdog, the envelope's
gate → clamp → limit chain, the write grid, feedback monitoring.

No bus, no clock, no port: the shell injects time (``now_ns``, monotonic nanoseconds), commands,
operator requests and serial bytes, and writes the returned bytes to the port. The shell must call
:meth:`SafetyController.step` at ≥ 200 Hz even when no command arrives (the watchdog runs on ticks);
while frames go out it may step at the write slots instead (:meth:`next_write_ns`, where the
watchdog is judged one slot ahead), as long as no two steps are more than 6.25 ms apart.

Safety notes that no software can change:

* **A real rig needs a hardwired emergency stop that cuts motor power.** :meth:`estop` here is a
  software request (a controlled stop and hold), not an emergency stop.
* **Stock SMC3 firmware holds its last target for 15 s at full power (then at quartered power) and
  never parks by itself.** If this process dies, the seat stays where it was last sent. Only a
  parking firmware fork or an independent watchdog relay on motor power closes that gap.

Modes and transitions (every one recorded with a :class:`Reason`)::

    SILENT --arm--> ARMING --1 s steady stream--> SOFT_START --caught up--> ACTIVE
    ARMING --disarm / timeout--> SILENT
    SOFT_START | ACTIVE --disarm (≤ 3°/s) | watchdog 100 ms (≤ 10°/s)--> PARKING --> PARKED
    PARKED --arm--> ARMING
    any --estop--> ESTOP;  any but ESTOP --fault--> FAULT;  ESTOP | FAULT --reset--> SILENT
    ESTOP | FAULT --park (operator, ≤ 3°/s from the measured pose)--> PARKING --> ESTOP | FAULT
    SOFT_START | ACTIVE --feedback lost | internal error--> PARKING (≤ 10°/s, open loop) --> FAULT
    SOFT_START | ACTIVE --engage mismatch (≤ 3°/s)--> PARKING;  ARMING --engage mismatch--> SILENT

The engaged heartbeat (R13, the panda pattern; only with ``engage_heartbeat`` on): a supervisor
says ten times a second whether the seat should be moving (:meth:`SafetyController.heartbeat`).
A seat that is arming or moving while the supervisor has said "not engaged" for three heartbeats
(the first and two periods more), or while no heartbeat has come for three periods, parks (or,
still arming, goes back to SILENT) with the reason ``ENGAGE_MISMATCH``; arming is refused while
the newest heartbeat says "not engaged" or is older than three periods.

While the seat is not being moved (SILENT, ARMING, PARKED, and FAULT or ESTOP once the stop has
come to rest) the firmware's target must be where the seat is: whatever it holds is where the seat
goes when its motors can move again (motor power back, a stuck motor freed, the drive to
mid-travel after a controller reset). So when the read-back shows the firmware holding something
else, the core sends the measured position as the target (and nothing otherwise). A motor that is
far from its target and not closing on it (lost motor power, a tripped driver, a jam) latches
FAULT within 200 ms and is held where it stands from then on. SOFT_START starts from the measured
position and closes in on the command stream at ≤ 3°/s. ESTOP and the other FAULTs stop in a
controlled way (the limiter brakes to rest, jerk-limited), then hold where the seat is. Faults and
estop latch: reset, then arm again, and soft start again; an operator park from a latched stop
brings the seat down first and leaves the latch in place.

No checksum on the wire: a read-back that jumps further than a motor can travel is ignored unless
it repeats, a disable bit must show in consecutive status replies, and the firmware version must
be answered the same twice.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

from drivesim.common.messages import PlatformMode as Mode  # the modes, defined once with the wire type
from drivesim.common.percentile import percentile
from drivesim.services.platform import smc3
from drivesim.services.platform.envelope import (
    NS_PER_S,
    Envelope,
    EnvelopeConfigError,
    EnvelopeLimits,
    PoseCommand,
    Ramp,
    RejectReason,
)
from drivesim.services.platform.kinematics import (
    KinematicsConfig,
    SeatPose,
    angle_to_count,
    channel_targets,
    counts_to_pose,
    pose_to_counts,
)

MOVING_MODES = frozenset({Mode.SOFT_START, Mode.ACTIVE, Mode.PARKING})
# How far the firmware's read-back target may sit from the read-back position before the seat is
# held where it stands: both are 8 bit (4 counts a step), so 4 counts of each plus one of margin.
HOLD_TOLERANCE_COUNTS = 9.0
# The write grid: its phase is set from the commands' arrivals when frames start going out (the
# seat at rest, nothing written yet), and afterwards moves at most this much per slot: 180 ppm of a
# 90 Hz slot, far beyond two hosts' clock drift and far inside what rounding targets to counts
# does to the written motion's rate, acceleration and jerk in real time (a larger step shortens a
# slot enough to break them: 0.1 ms did). It then lands this margin after the late arrivals; a
# shell late by more than MAX_CATCH_UP_SLOTS starts a new grid.
PHASE_STEP_NS = 1_000
PHASE_MARGIN_NS = 200_000
# The arrivals it follows (11 s at 90 Hz), and where among them: after 99 in 100, so the few
# commands later than their slot (they wait for the next) stay at the p99 of latency. A long
# window, so that quantile rests on ten arrivals, not two: with fewer, one hiccup of the sender's
# host moved the target by milliseconds and the slow steering never settled. It is looked at
# every PHASE_LOOK_SLOTS slots (the steering moves 64 µs meanwhile at most).
PHASE_WINDOW = 1024
PHASE_QUANTILE = 99.0
PHASE_LOOK_SLOTS = 64
# Two crystals' worst disagreement the grid follows as a drift (each ±100 ppm, a generous bound).
MAX_CLOCK_DRIFT_PPM = 200.0
MAX_CATCH_UP_SLOTS = 12
STARVED_NS = 50_000_000  # a gap between steps this long means the loop was starved


def interquartile_mean(values: list[int]) -> float:
    """The mean of the middle half: as steady as the mean for jittered phases, and a run of
    outliers shorter than a quarter of them does not move it."""
    ordered = sorted(values)
    n = len(ordered)
    middle = ordered[n // 4 : n - n // 4]
    return sum(middle) / len(middle)


def phase_target_ns(arrivals: Sequence[int], slot_ns: int) -> int | None:
    """A time the write slots should fall on (modulo one slot): just after the PHASE_QUANTILE
    of the recent arrivals' phases, plus a margin; None without a steady stream to follow.

    The phases are taken over the command period (one or more whole slots: two at 90 Hz),
    centred on their circular mean, so a spread of arrivals up to most of a command period is
    seen as it is, not wrapped around one slot. Any slot of the grid may be the one just after
    them."""
    if len(arrivals) < 16:
        return None
    # The median gap, not the mean: one pause in the window (a restarted sender, a stall before
    # the arm) does not hide the steady stream around it.
    gap = percentile([b - a for a, b in itertools.pairwise(arrivals)], 50)
    slots_per_command = max(1, round(gap / slot_ns))
    if abs(gap - slots_per_command * slot_ns) > 0.1 * slot_ns:
        # Not one command per whole number of slots (a stream at another rate): there is no
        # phase to lock onto; the grid keeps its own.
        return None
    period = slots_per_command * slot_ns
    half = period // 2
    newest = arrivals[-1]
    # The phases' centre is their circular mean (each arrival a point on the period's circle), so
    # the bulk sits in the middle of (-P/2, P/2] however it lies around the newest arrival: a
    # median of phases taken against the newest one wrapped a spread stream (a jump in phase
    # plus jitter) around the circle and cut it in two.
    w = 2 * math.pi / period
    x = sum(math.cos(w * (a - newest)) for a in arrivals)
    y = sum(math.sin(w * (a - newest)) for a in arrivals)
    centre = newest + round(math.atan2(y, x) / w)
    late = [((a - centre + half) % period) - half for a in arrivals]
    # A stream whose clock runs slower than ours (another host) comes steadily later, and the
    # quantile of the whole window then lags its newest arrivals by about the drift between the
    # window's two halves: those arrivals would pass the grid and wait a whole slot. The target
    # is carried forward by that much, taken as the difference of the halves' interquartile means (a
    # run of late arrivals shorter than a quarter of a half does not move it) and capped at what two
    # clocks MAX_CLOCK_DRIFT_PPM apart drift over half the window: a jump in phase (another sender
    # took over) is not a drift, and uncapped it carried the target past the stream by the whole
    # jump for the window's length. Only forward: a grid a little late costs latency, one a
    # little early a slot.
    h = len(late) // 2
    cap = MAX_CLOCK_DRIFT_PPM * 1e-6 * (newest - arrivals[0]) / 2
    drift = min(cap, max(0.0, interquartile_mean(late[h:]) - interquartile_mean(late[:h])))
    return centre + int(percentile(late, PHASE_QUANTILE, rule="above") + drift) + PHASE_MARGIN_NS


class Reason(Enum):
    """Why a transition happened. Fixed set; there is no 'unknown'."""

    BOOT = "boot"
    ARM_REQUESTED = "arm_requested"
    STREAM_STEADY = "stream_steady"
    ARM_TIMEOUT = "arm_timeout"
    OUTSIDE_ENVELOPE = "outside_envelope"
    SOFT_START_DONE = "soft_start_done"
    DISARM_REQUESTED = "disarm_requested"
    WATCHDOG = "watchdog"
    PARK_DONE = "park_done"
    ESTOP = "estop"
    RESET = "reset"
    SERIAL_FAULT = "serial_fault"
    FEEDBACK_LOST = "feedback_lost"
    TRACKING_ERROR = "tracking_error"
    TARGET_MISMATCH = "target_mismatch"
    MOTOR_DISABLED = "motor_disabled"
    MOTOR_POWER_LOST = "motor_power_lost"
    OPERATOR_PARK = "operator_park"
    INTERNAL_ERROR = "internal_error"
    ENGAGE_MISMATCH = "engage_mismatch"


class FaultCode(Enum):
    SERIAL = "serial"
    FEEDBACK_LOST = "feedback_lost"
    TRACKING_ERROR = "tracking_error"
    TARGET_MISMATCH = "target_mismatch"
    MOTOR_DISABLED = "motor_disabled"
    MOTOR_POWER = "motor_power"
    INTERNAL = "internal"


_FAULT_REASON = {
    FaultCode.SERIAL: Reason.SERIAL_FAULT,
    FaultCode.FEEDBACK_LOST: Reason.FEEDBACK_LOST,
    FaultCode.TRACKING_ERROR: Reason.TRACKING_ERROR,
    FaultCode.TARGET_MISMATCH: Reason.TARGET_MISMATCH,
    FaultCode.MOTOR_DISABLED: Reason.MOTOR_DISABLED,
    FaultCode.MOTOR_POWER: Reason.MOTOR_POWER_LOST,
    FaultCode.INTERNAL: Reason.INTERNAL_ERROR,
}
# Faults after which the motors are not following their targets: the seat is held where it is
# measured at once (a controlled stop on the limiter would run ahead of a seat that does not move).
_MOTORS_NOT_FOLLOWING = frozenset({FaultCode.TRACKING_ERROR, FaultCode.MOTOR_DISABLED, FaultCode.MOTOR_POWER})
# Faults after which the motors still follow and the link still writes, but the seat cannot be
# watched (or its controller is not trusted to hold it): park it open-loop, then latch FAULT.
_PARK_THEN_LATCH = frozenset({FaultCode.FEEDBACK_LOST, FaultCode.INTERNAL})


class Refusal(Enum):
    """Why an operator request (arm, reset, disarm) was refused. Not a transition."""

    FAULT_LATCHED = "fault_latched"
    ALREADY_ARMED = "already_armed"
    NOT_ARMED = "not_armed"
    PARKING = "parking"
    LINK_DOWN = "link_down"
    NO_FEEDBACK = "no_feedback"
    FIRMWARE_UNKNOWN = "firmware_unknown"
    OUTSIDE_ENVELOPE = "outside_envelope"
    MOVING = "moving"
    NOTHING_TO_RESET = "nothing_to_reset"
    NOT_ENGAGED = "not_engaged"
    NO_HEARTBEAT = "no_heartbeat"


@dataclass(frozen=True, slots=True)
class Transition:
    time_ns: int
    old: Mode | None  # None only for the boot record
    new: Mode
    reason: Reason
    detail: str = ""


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Everything the core needs; validated at construction (refuse to start on bad config)."""

    limits: EnvelopeLimits = field(default_factory=EnvelopeLimits)
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    watchdog_ms: float = 100.0  # no valid command for this long: park
    arm_stream_s: float = 1.0
    arming_timeout_s: float = 10.0
    soft_rate_deg_s: float = 3.0  # below tilt perception (Groen & Bles 2004)
    soft_accel_deg_s2: float = 10.0
    park_rate_deg_s: float = 3.0
    park_accel_deg_s2: float = 10.0
    watchdog_park_rate_deg_s: float = 10.0
    watchdog_park_accel_deg_s2: float = 20.0
    soft_start_done_deg: float = 0.1
    park_pose_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_tolerance_deg: float = 0.5  # measured pose may sit this far outside the envelope
    feedback_poll_period_s: float = 0.02
    feedback_timeout_s: float = 0.25
    tracking_error_deg: float = 4.0  # motor degrees between the target the firmware holds and the read-back
    tracking_error_time_s: float = 0.3
    target_mismatch_counts: int = 12  # firmware-reported target vs what we sent (8-bit read-back)
    target_mismatch_time_s: float = 0.3
    version_query_period_s: float = 0.5
    expected_firmware_version: int | None = smc3.EXPECTED_VERSION  # None: do not check
    clip_margin_counts: int = 20  # keep targets this far inside the firmware clip band
    firmware_clip_min: int = 100
    # Lost motor power (the hardwired e-stop, a tripped supply): a motor this far from its target
    # that has not moved this much towards it within the time is not being driven.
    motor_power_error_counts: float = 12.0
    motor_power_progress_counts: float = 4.0  # one read-back step
    motor_power_time_s: float = 0.15
    hold_refresh_s: float = 0.2  # a held target is sent again this often (no checksum on the wire)
    # A read-back further than a motor can travel since the last one (plus this) is a corrupt
    # reply: ignored, unless it repeats (the seat really is there).
    feedback_outlier_counts: float = 16.0
    feedback_outliers_to_accept: int = 3
    disabled_replies_to_fault: int = 2  # consecutive status replies with a disable bit (no checksum)
    # R13: a supervisor's engaged heartbeat must allow the motion (False: no supervisor on this rig).
    engage_heartbeat: bool = False
    engage_period_s: float = 0.1  # the heartbeat's period (10 Hz)
    engage_periods: int = 3  # "not engaged" or absent for this many periods: park

    def __post_init__(self) -> None:
        lim = self.limits
        positives = (
            "watchdog_ms",
            "arm_stream_s",
            "arming_timeout_s",
            "soft_start_done_deg",
            "start_tolerance_deg",
            "feedback_poll_period_s",
            "feedback_timeout_s",
            "tracking_error_deg",
            "tracking_error_time_s",
            "target_mismatch_time_s",
            "version_query_period_s",
            "motor_power_error_counts",
            "motor_power_progress_counts",
            "motor_power_time_s",
            "hold_refresh_s",
            "feedback_outlier_counts",
            "engage_period_s",
        )
        for name in positives:
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise EnvelopeConfigError(f"{name} must be > 0, got {value!r}")
        if self.watchdog_ms > 200.0:
            raise EnvelopeConfigError("watchdog_ms above 200 ms is too slow for a seated person")
        for rate_name, accel_name in (
            ("soft_rate_deg_s", "soft_accel_deg_s2"),
            ("park_rate_deg_s", "park_accel_deg_s2"),
            ("watchdog_park_rate_deg_s", "watchdog_park_accel_deg_s2"),
        ):
            rate, accel = getattr(self, rate_name), getattr(self, accel_name)
            if not 0 < rate <= lim.rate_max_deg_s or not 0 < accel <= lim.accel_max_deg_s2:
                raise EnvelopeConfigError(f"{rate_name}/{accel_name} must be > 0 and within the envelope")
        if self.soft_rate_deg_s > 3.0 or self.park_rate_deg_s > 3.0:
            raise EnvelopeConfigError("soft start and normal park must stay ≤ 3°/s (below perception)")
        if self.watchdog_park_rate_deg_s > 10.0 or self.watchdog_park_accel_deg_s2 > 20.0:
            raise EnvelopeConfigError("watchdog park must stay ≤ 10°/s and ≤ 20°/s²")
        if self.motor_power_time_s + self.feedback_poll_period_s > 0.2:
            raise EnvelopeConfigError("motor_power_time_s plus a poll period must stay within 0.2 s")
        if not isinstance(self.engage_heartbeat, bool):
            raise EnvelopeConfigError("engage_heartbeat must be true or false")
        if self.engage_period_s * self.engage_periods > 0.35:
            raise EnvelopeConfigError("engage_period_s × engage_periods must stay within 0.35 s (R13)")
        for name in ("feedback_outliers_to_accept", "disabled_replies_to_fault", "engage_periods"):
            if not isinstance(getattr(self, name), int) or not 1 <= getattr(self, name) <= 10:
                raise EnvelopeConfigError(f"{name} must be an integer 1..10")
        if self.feedback_timeout_s < 2 * self.feedback_poll_period_s:
            raise EnvelopeConfigError("feedback_timeout_s must cover at least two poll periods")
        # Every motor's full envelope travel must land inside the firmware clip band, with margin.
        low = self.firmware_clip_min + self.clip_margin_counts
        high = 1023 - low
        for motor in self.kinematics.motors:
            for sign in (-1.0, 1.0):
                count = angle_to_count(sign * math.radians(lim.motor_angle_max_deg), motor)
                if not low <= count <= high:
                    raise EnvelopeConfigError(
                        f"motor {motor.channel}: ±{lim.motor_angle_max_deg}° maps to count {count:.0f}, "
                        f"outside the clip band with margin [{low}, {high}]"
                    )
        from drivesim.services.platform.envelope import EnvelopeRegion

        park = SeatPose(*(math.radians(v) for v in self.park_pose_deg))
        if not EnvelopeRegion(lim, self.kinematics.geometry).contains(park):
            raise EnvelopeConfigError(f"park pose {self.park_pose_deg} is outside the envelope")


@dataclass(frozen=True, slots=True)
class SafetySnapshot:
    time_ns: int
    mode: Mode
    commanded_pose: SeatPose | None  # last accepted command (radians), before limiting
    limited_pose: SeatPose | None  # last emitted pose (radians)
    delivered_pose: SeatPose | None  # from filtered feedback through inverse kinematics
    motor_targets: tuple[int, int, int] | None  # last sent counts (front_left, front_right, rear)
    motor_feedback: tuple[float | None, float | None, float | None]  # filtered counts
    motor_velocity: tuple[float | None, float | None, float | None]  # counts/s
    firmware_targets: tuple[int | None, int | None, int | None]  # what the firmware says it holds
    faults: tuple[FaultCode, ...]
    rejected: dict[RejectReason, int]
    last_reason: Reason
    last_refusal: Refusal | None
    frames_sent: int
    link_ok: bool
    firmware_version: int | None
    bad_reply_frames: int


@dataclass(frozen=True, slots=True)
class SafetyOutput:
    serial: bytes | None  # write all of it in one call, or nothing
    transitions: tuple[Transition, ...]  # since the previous step


# The motor-feedback filter's model, in read-back counts: constant velocity, white-noise
# acceleration of variance FEEDBACK_ACCEL_VAR (counts/s²)², 4-count quantisation on the reading.
FEEDBACK_ACCEL_VAR = 1e8
FEEDBACK_MEASUREMENT_VAR = 2.0  # the quantisation's 4²/12 plus a little noise
FEEDBACK_INITIAL_VAR = (16.0, 1e4)  # position (counts²), velocity ((counts/s)²)


class _MotorFeedback:
    """Constant-velocity Kalman filter on one motor's 8-bit read-back (counts).

    The textbook predict and update (Joseph form) written out for two states and one scalar
    reading: it runs in the safety loop, where filterpy's matrix version cost about 0.26 ms per
    update after the loop had idled one period (numpy on 2×2 arrays), three per feedback reply,
    and held the loop while a command waited. ``tests/platform/test_motor_feedback.py`` holds
    it to filterpy's ``KalmanFilter`` with the same model.
    """

    __slots__ = (
        "disabled_seen",
        "firmware_target",
        "judged_ns",
        "last_ns",
        "mismatch_since_ns",
        "outliers",
        "p00",
        "p01",
        "p10",
        "p11",
        "reading",
        "stall_pos",
        "stall_since_ns",
        "track_since_ns",
        "x0",
        "x1",
    )

    def __init__(self) -> None:
        self.last_ns: int | None = None
        self.judged_ns: int | None = None  # the newest answer that was judged (at the polls' spacing)
        self.firmware_target: int | None = None
        self.track_since_ns: int | None = None
        self.mismatch_since_ns: int | None = None
        self.stall_since_ns: int | None = None  # last on target or closing in (None: not judged)
        self.stall_pos = 0.0
        self.outliers = 0  # consecutive read-backs rejected as implausible
        self.disabled_seen = 0  # consecutive status replies with this motor's disable bit
        self.reading: float | None = None  # the newest accepted read-back (counts, 4-count steps)
        self.x0 = self.x1 = 0.0  # position (counts), velocity (counts/s)
        self.p00 = self.p01 = self.p10 = self.p11 = 0.0  # covariance, row by row

    def update(self, now_ns: int, counts: float) -> None:
        if self.last_ns is None:
            self.x0, self.x1 = counts, 0.0
            self.p00, self.p11 = FEEDBACK_INITIAL_VAR
            self.p01 = self.p10 = 0.0
            self.last_ns = now_ns
            return
        dt = min(1.0, max(1e-4, (now_ns - self.last_ns) / NS_PER_S))
        self.last_ns = now_ns
        # Predict: x = F x, P = F P Fᵀ + Q with F = [[1, dt], [0, 1]] and the discrete white-noise Q.
        x0 = self.x0 + dt * self.x1
        x1 = self.x1
        a = self.p00 + dt * self.p10  # F P
        b = self.p01 + dt * self.p11
        c, d = self.p10, self.p11
        q = FEEDBACK_ACCEL_VAR
        p00 = a + dt * b + 0.25 * dt**4 * q
        p01 = b + 0.5 * dt**3 * q
        p10 = c + dt * d + 0.5 * dt**3 * q
        p11 = d + dt**2 * q
        # Update with the reading z = x0 + noise: K = P Hᵀ / S, P = (I − K H) P (I − K H)ᵀ + K R Kᵀ.
        r = FEEDBACK_MEASUREMENT_VAR
        si = 1.0 / (p00 + r)
        k0, k1 = p00 * si, p10 * si
        y = counts - x0
        self.x0 = x0 + k0 * y
        self.x1 = x1 + k1 * y
        m = 1.0 - k0
        a00, a01 = m * p00, m * p01  # (I − K H) P
        a10, a11 = p10 - k1 * p00, p11 - k1 * p01
        self.p00 = a00 * m + k0 * r * k0
        self.p01 = a01 - a00 * k1 + k0 * r * k1
        self.p10 = a10 * m + k1 * r * k0
        self.p11 = a11 - a10 * k1 + k1 * r * k1

    @property
    def position(self) -> float | None:
        return None if self.last_ns is None else self.x0

    @property
    def velocity(self) -> float | None:
        return None if self.last_ns is None else self.x1


class SafetyController:
    """The actuator's logic. Inputs: :meth:`step`, operator requests, :meth:`feed_serial`."""

    def __init__(self, config: SafetyConfig | None = None, now_ns: int = 0) -> None:
        self.config = config = config or SafetyConfig()
        lim = config.limits
        self.limits = lim
        self.kinematics = config.kinematics
        # The one gate → clamp → limit chain; its parts are named here for the checks around it.
        self.envelope = Envelope(lim, config.kinematics.geometry)
        self.gate = self.envelope.gate
        self.limiter = self.envelope.limiter
        self.region = self.envelope.region
        self.ramp = Ramp()
        self.parser = smc3.ReplyParser()
        self._frame_ns = round(lim.frame_period_s * NS_PER_S)
        self._watchdog_ns = round(config.watchdog_ms * 1_000_000)
        self._arm_stream_ns = round(config.arm_stream_s * NS_PER_S)
        self._park_pose = SeatPose(*(math.radians(v) for v in config.park_pose_deg))
        self._deg = math.radians(1.0)
        self.mode = Mode.SILENT
        self.last_reason = Reason.BOOT
        self.last_refusal: Refusal | None = None
        self._transitions: list[Transition] = [Transition(now_ns, None, Mode.SILENT, Reason.BOOT)]
        self.faults: list[FaultCode] = []
        self._last_valid_ns: int | None = None
        self._stream_start_ns: int | None = None
        self._arm_ns = 0
        self.commanded_pose: SeatPose | None = None
        self._emitting = False
        self._next_frame_ns = now_ns  # the next write slot (a uniform grid while frames go out)
        self._arrivals: deque[int] = deque(maxlen=PHASE_WINDOW)  # receive times of the followed commands
        self._steer_ns = 0  # what is left of the grid's phase correction
        self._slots_since_steer = 0
        self._park_fast = False
        self.limited_pose: SeatPose | None = None
        self.motor_targets: tuple[int, int, int] | None = None
        self._sent_history: deque[tuple[int, tuple[int, int, int]]] = deque(maxlen=64)
        self.frames_sent = 0
        self.link_ok = True
        self.firmware_version: int | None = None
        self._feedback = [_MotorFeedback(), _MotorFeedback(), _MotorFeedback()]
        self._next_poll_ns = now_ns
        self._next_version_ns = now_ns
        self._target_hold = self.limiter.rest_pose
        self._soft_prev_target: SeatPose | None = None
        self._soft_target_velocity = [0.0, 0.0, 0.0]
        # A park that started from FAULT or ESTOP (or a fault that parks first) ends back in this
        # latched mode: the seat is down, the fault still needs a reset.
        self._return_to: tuple[Mode, Reason, str] | None = None
        self._next_hold_ns = now_ns
        self.hold_frames = 0  # target frames sent to hold the seat where it is measured
        self.feedback_outliers = 0
        self.stale_replies = 0  # read-back answers that came bunched after a gap: not judged
        self._version_candidate: int | None = None
        self._last_step_ns = now_ns
        self.parameter_replies: dict[str, tuple[int, int]] = {}  # newest answer per letter (tune read-back)
        # The supervisor's engaged heartbeat (R13): when the newest came, what it said, and since
        # when it has said "not engaged" (the first heartbeat of that run; None: it says engaged).
        self._engage_period_ns = round(config.engage_period_s * NS_PER_S)
        self.heartbeat_ns: int | None = None
        self.heartbeat_engaged = False
        self._not_engaged_since_ns: int | None = None

    # -- operator and link inputs ---------------------------------------------------------------

    def arm(self, now_ns: int) -> Refusal | None:
        refusal = self._arm_refusal(now_ns)
        self.last_refusal = refusal
        if refusal is None:
            # The 1 s of steady stream counts from here, under a fresh sequence baseline (a
            # restarted upstream may begin a new sequence); nothing from before the arm counts.
            self.gate.reset_frames()
            self._stream_start_ns = self._last_valid_ns = None
            self.envelope.target = None
            self._arm_ns = now_ns
            self._transition(now_ns, Mode.ARMING, Reason.ARM_REQUESTED)
        return refusal

    def disarm(self, now_ns: int) -> Refusal | None:
        if self.mode is Mode.ARMING:
            self._transition(now_ns, Mode.SILENT, Reason.DISARM_REQUESTED)
            refusal = None
        elif self.mode in (Mode.SOFT_START, Mode.ACTIVE):
            self._start_park(now_ns, fast=False, reason=Reason.DISARM_REQUESTED)
            refusal = None
        elif self.mode in (Mode.FAULT, Mode.ESTOP):
            return self.park(now_ns)  # the way down from a latched stop
        else:
            refusal = Refusal.NOT_ARMED
        self.last_refusal = refusal
        return refusal

    def park(self, now_ns: int) -> Refusal | None:
        """The operator's way down: park from where the seat is measured, at ≤ 3°/s.

        Allowed whenever the link is up and the read-back is fresh — from FAULT and ESTOP too
        (the latch stays: the park ends back in that mode, and a reset is still needed), and
        never cut short: only an e-stop or a fault stops it. Following seats park as on disarm.
        """
        mode = self.mode
        if mode in (Mode.SOFT_START, Mode.ACTIVE):
            return self.disarm(now_ns)
        refusal: Refusal | None = None
        measured = self.delivered_pose()
        if mode is Mode.PARKING:
            refusal = Refusal.PARKING
        elif not self.link_ok:
            refusal = Refusal.LINK_DOWN
        elif measured is None or not self._feedback_fresh(now_ns):
            refusal = Refusal.NO_FEEDBACK
        elif not self._emitting and self.region.distance_outside(measured) > math.radians(
            self.config.start_tolerance_deg
        ):
            refusal = Refusal.OUTSIDE_ENVELOPE
        self.last_refusal = refusal
        if refusal is not None or measured is None:
            return refusal
        if mode in (Mode.FAULT, Mode.ESTOP):
            self._return_to = (mode, Reason.PARK_DONE, f"parked by the operator; {mode.value} still latched")
        if self._emitting:
            # A controlled stop is still braking: the park takes over from the limiter's state
            # (and its write grid).
            self.ramp.reset(self.limiter.rest_pose)
        else:
            self.limiter.reset(measured)
            self.ramp.reset(self.limiter.output)
            self._next_frame_ns = now_ns
        self._park_fast = False
        self._emitting = True
        self._transition(now_ns, Mode.PARKING, Reason.OPERATOR_PARK)
        return None

    def heartbeat(self, now_ns: int, engaged: bool) -> None:
        """The supervisor's engaged heartbeat arrived (``engaged``: the seat should be moving now)."""
        self.heartbeat_ns = now_ns
        self.heartbeat_engaged = engaged
        if engaged:
            self._not_engaged_since_ns = None
        elif self._not_engaged_since_ns is None:
            self._not_engaged_since_ns = now_ns

    def estop(self, now_ns: int) -> None:
        if self.mode is not Mode.ESTOP:
            self._return_to = None  # an e-stop during a park holds; the operator may park again
            self._hold_in_place()
            self._transition(now_ns, Mode.ESTOP, Reason.ESTOP)

    def internal_error(self, now_ns: int, detail: str) -> None:
        """The shell caught an exception in its loop: park (if moving) and latch, never freeze."""
        self._fault(now_ns, FaultCode.INTERNAL, detail)

    def reset(self, now_ns: int) -> Refusal | None:
        if self.mode not in (Mode.FAULT, Mode.ESTOP):
            refusal: Refusal | None = Refusal.NOTHING_TO_RESET
        elif not self.link_ok:
            refusal = Refusal.LINK_DOWN
        elif self._emitting:
            refusal = Refusal.MOVING  # let the controlled stop finish first
        else:
            refusal = None
            self.faults.clear()
            self._return_to = None
            for fb in self._feedback:
                fb.track_since_ns = fb.mismatch_since_ns = fb.stall_since_ns = None
            self._transition(now_ns, Mode.SILENT, Reason.RESET)
        self.last_refusal = refusal
        return refusal

    def link_fault(self, now_ns: int, detail: str = "") -> None:
        """The shell lost the port (gone, EOF, write timeout...). Latches FAULT."""
        self.link_ok = False
        self._emitting = False  # nothing can be sent; on reconnect we must not resume the old target
        if self.mode is Mode.PARKING:
            self._return_to = None  # the park cannot go on: latch where it stands
        self._fault(now_ns, FaultCode.SERIAL, detail)

    def link_restored(self, now_ns: int) -> None:
        """The port is open again. The firmware may have reset (a stock UNO does on every open that
        raises DTR): forget feedback, version and what it holds, and hold the seat where it is
        measured first (no target goes out before a fresh read-back)."""
        self.link_ok = True
        self.firmware_version = self._version_candidate = None
        self._feedback = [_MotorFeedback(), _MotorFeedback(), _MotorFeedback()]
        self.parser = smc3.ReplyParser()
        self.motor_targets = None
        self._sent_history.clear()
        self._next_poll_ns = self._next_version_ns = self._next_hold_ns = now_ns

    def feed_serial(self, now_ns: int, data: bytes) -> None:
        """Bytes read from the port."""
        for reply in self.parser.feed(data):
            if isinstance(reply, smc3.PositionReply):
                self._on_position(now_ns, reply)
            elif isinstance(reply, smc3.StatusReply):
                # A cutoff trip latches in the firmware, so it shows in every status reply; one
                # reply with a bit set may be a corrupt byte (the protocol has no checksum).
                index = self._motor_index(reply.motor)
                fb = self._feedback[index] if index is not None else None
                if fb is None:
                    continue
                if reply.disabled_bits & 0x07:
                    fb.disabled_seen += 1
                    if fb.disabled_seen >= self.config.disabled_replies_to_fault:
                        self._fault(now_ns, FaultCode.MOTOR_DISABLED, f"disable bits {reply.disabled_bits:03b}")
                else:
                    fb.disabled_seen = 0
            elif isinstance(reply, smc3.ParameterReply):
                self.parameter_replies[reply.letter] = (reply.d1, reply.d2)
            elif isinstance(reply, smc3.VersionReply):
                # The same answer twice: one corrupt reply must not decide what the board is.
                if reply.version == self._version_candidate:
                    self.firmware_version = reply.version
                else:
                    self._next_version_ns = now_ns  # ask again at once
                self._version_candidate = reply.version

    # -- the tick -------------------------------------------------------------------------------

    def next_write_ns(self) -> int | None:
        """The next write slot while frames go out (None: nothing to write on the grid)."""
        return self._next_frame_ns if self._emitting and self.link_ok else None

    def slot_due(self, now_ns: int) -> bool:
        """Whether a step now writes a frame (a command handed in now is written now)."""
        return self._emitting and self.link_ok and now_ns >= self._next_frame_ns

    def _phase_target_ns(self) -> int | None:
        return phase_target_ns(self._arrivals, self._frame_ns)

    def _phase_step(self) -> int:
        """This slot's shift of the grid (|shift| ≤ PHASE_STEP_NS) towards the phase target, as
        the last look (:meth:`look_at_phase`) set it."""
        self._slots_since_steer += 1
        if self.mode not in (Mode.SOFT_START, Mode.ACTIVE):
            return 0
        step = max(-PHASE_STEP_NS, min(PHASE_STEP_NS, self._steer_ns))
        self._steer_ns -= step
        return step

    def look_at_phase(self) -> None:
        """Every PHASE_LOOK_SLOTS slots, where the grid should steer: to the nearest slot to the
        phase target, within half a slot.

        The shell calls this after a step's bytes are out, not inside :meth:`step`: the look
        (1024 arrivals sorted three times) takes most of a millisecond of Python, and inside the
        step it delayed one write in 64, more than the 1 % a p99 leaves."""
        if self._slots_since_steer < PHASE_LOOK_SLOTS or self.mode not in (Mode.SOFT_START, Mode.ACTIVE):
            return
        self._slots_since_steer = 0
        target = self._phase_target_ns()
        slot, half_slot = self._frame_ns, self._frame_ns // 2
        self._steer_ns = 0 if target is None else ((target - self._next_frame_ns + half_slot) % slot) - half_slot

    def step(self, now_ns: int, command: PoseCommand | None = None) -> SafetyOutput:
        if now_ns - self._last_step_ns > STARVED_NS:
            # This loop did not run for a while (a starved host): whether a motor followed its
            # targets, or the firmware held them, meanwhile cannot be judged from what was (not)
            # seen; judge afresh from here.
            for fb in self._feedback:
                fb.stall_since_ns = fb.track_since_ns = fb.mismatch_since_ns = None
        self._last_step_ns = now_ns
        fresh = command is not None and self.envelope.accept(now_ns, command) is None
        if command is not None and fresh:
            last = self._last_valid_ns
            if last is None or now_ns - last > self._watchdog_ns:
                self._stream_start_ns = now_ns  # a new steady stream starts here
                self._arrivals.clear()  # and its phase is its own
            self._last_valid_ns = now_ns
            # Its receive time: the write grid's phase is steered to come just after nearly all
            # of them, so a command rarely waits long for its slot (see _phase_step).
            self._arrivals.append(command.received_ns)
            self.commanded_pose = command.pose

        mode = self.mode
        if mode in MOVING_MODES:
            self._check_feedback_fresh(now_ns)
        mode = self.mode
        mismatch = self._engage_mismatch(now_ns) if mode in (Mode.ARMING, Mode.SOFT_START, Mode.ACTIVE) else None
        if mode is Mode.ARMING:
            if mismatch is not None:
                self._transition(now_ns, Mode.SILENT, Reason.ENGAGE_MISMATCH, mismatch)
            else:
                self._arming(now_ns)
        elif mode in (Mode.SOFT_START, Mode.ACTIVE) and not self._stream_alive_at_next_slot(now_ns):
            self._start_park(now_ns, fast=True, reason=Reason.WATCHDOG)
        elif mode in (Mode.SOFT_START, Mode.ACTIVE) and mismatch is not None:
            # The supervisor does not want the seat moving (or is gone): park as a disarm does.
            self._start_park(now_ns, fast=False, reason=Reason.ENGAGE_MISMATCH, detail=mismatch)

        out = bytearray()
        # Frames go out on the core's own clock: one limiter frame per slot, slots exactly one
        # frame period apart (the grid's phase follows the command arrivals by at most
        # PHASE_STEP_NS a slot, see _phase_step). The envelope's bounds are per frame of a
        # uniform grid, so on the written frames they hold in real time, whatever the commands'
        # arrival pattern: a command waits for the next slot. A slot the shell was late for by a
        # whole period is stepped without being written (the trajectory stays on the grid; a
        # subset of a uniform grid keeps every bound).
        if self._emitting and self.link_ok and now_ns >= self._next_frame_ns:
            slot = self._frame_ns
            missed = min((now_ns - self._next_frame_ns) // slot, MAX_CATCH_UP_SLOTS)
            for k in range(missed):
                if not self._emitting:
                    break
                self._frame(self._next_frame_ns + k * slot, written=False)
            if self._emitting:
                self._frame(now_ns)
                if self.motor_targets is not None:
                    out += smc3.encode_targets(channel_targets(self.motor_targets, self.kinematics))
            self._next_frame_ns += (missed + 1) * slot + self._phase_step()
            if self._next_frame_ns <= now_ns:  # later than MAX_CATCH_UP_SLOTS: a new grid from here
                self._next_frame_ns = now_ns + slot
        elif self.link_ok and not self._emitting and self.mode not in MOVING_MODES:
            hold = self._hold_targets(now_ns)
            if hold is not None:
                out += smc3.encode_targets(channel_targets(hold, self.kinematics))
        if self.link_ok:
            if now_ns >= self._next_poll_ns or not self._feedback_fresh(now_ns):
                # Without fresh read-back (just opened, a controller in its bootloader) every step
                # asks: the first answer must come as soon as the firmware runs, to hold the seat.
                out += smc3.FEEDBACK_POLL + smc3.STATUS_POLL
                self._next_poll_ns = now_ns + round(self.config.feedback_poll_period_s * NS_PER_S)
            if self.firmware_version is None and now_ns >= self._next_version_ns:
                out += smc3.VERSION_QUERY
                self._next_version_ns = now_ns + round(self.config.version_query_period_s * NS_PER_S)

        transitions = tuple(self._transitions)
        self._transitions.clear()
        return SafetyOutput(bytes(out) if out else None, transitions)

    # -- internals ------------------------------------------------------------------------------

    def _transition(self, now_ns: int, new: Mode, reason: Reason, detail: str = "") -> None:
        self._transitions.append(Transition(now_ns, self.mode, new, reason, detail))
        self.mode = new
        self.last_reason = reason

    def _fault(self, now_ns: int, code: FaultCode, detail: str) -> None:
        if code not in self.faults:
            self.faults.append(code)
        reason = _FAULT_REASON[code]
        mode = self.mode
        if code in _MOTORS_NOT_FOLLOWING:
            # A controlled stop would run ahead of motors that do not move: hold where they are.
            self._emitting = False
            if mode is Mode.PARKING:
                self._return_to = None
        if mode in (Mode.FAULT, Mode.ESTOP):
            return  # already latched; the fault list records the extra cause
        if code in _PARK_THEN_LATCH and self.link_ok and mode in MOVING_MODES and self._emitting:
            # The motors follow and the link writes, but the seat cannot be watched (or the loop
            # failed): a tilted seat held in FAULT is the worse answer. Park it open-loop at the
            # watchdog's rate, then latch.
            if self._return_to is None or self._return_to[0] is not Mode.FAULT:
                self._return_to = (Mode.FAULT, reason, detail)
            if mode is not Mode.PARKING:
                self._start_park(now_ns, fast=True, reason=reason)
            return
        if self._emitting:
            self._hold_in_place()
        self._return_to = None
        self._transition(now_ns, Mode.FAULT, reason, detail)

    def _hold_targets(self, now_ns: int) -> tuple[int, int, int] | None:
        """Targets that hold the seat where it is measured, when the firmware holds something else.

        Whatever the firmware holds is where the seat goes the moment its motors can move again
        (motor power back, a stuck motor freed, the drive to mid-travel after a reset): so while
        the seat is not being moved, the firmware's target must be where the seat is. A target
        consistent with the read-back is left alone (no frames while all is well); otherwise the
        read-back's position is sent, again every ``hold_refresh_s`` while it is still off.
        Only with fresh read-back: with none, nothing better is known than what it holds.
        """
        if not self._feedback_fresh(now_ns) or now_ns < self._next_hold_ns:
            return None
        sent = self.motor_targets
        hold: list[int] = []
        off = False
        for i, fb in enumerate(self._feedback):
            if fb.reading is None or fb.firmware_target is None:
                return None
            # The 8-bit read-back gives the position and the held target to 4 counts each: both
            # lie in [value, value + 3], so compare (and hold) the steps' centres.
            reading = fb.reading + 1.5
            if abs(fb.firmware_target + 1.5 - reading) > HOLD_TOLERANCE_COUNTS:
                off = True
            previous = sent[i] if sent is not None else None
            if previous is not None and abs(previous - reading) <= 2.0:
                hold.append(previous)  # the last target sent is where the seat stands: keep it exactly
            else:
                hold.append(round(reading))
        if not off:
            return None
        low = self.config.firmware_clip_min
        counts = (
            min(1023 - low, max(low, hold[0])),
            min(1023 - low, max(low, hold[1])),
            min(1023 - low, max(low, hold[2])),
        )
        self.motor_targets = counts
        self._sent_history.append((now_ns, counts))
        self._next_hold_ns = now_ns + round(self.config.hold_refresh_s * NS_PER_S)
        self.hold_frames += 1
        return counts

    def _hold_in_place(self) -> None:
        """Controlled stop: freeze the limiter's target; frames continue until the output settles."""
        if self.mode in MOVING_MODES and self.link_ok:
            self._emitting = True
        self._target_hold = self.limiter.rest_pose

    def _arm_refusal(self, now_ns: int) -> Refusal | None:
        mode = self.mode
        if mode in (Mode.FAULT, Mode.ESTOP) or self._return_to is not None:
            return Refusal.FAULT_LATCHED
        if mode in (Mode.ARMING, Mode.SOFT_START, Mode.ACTIVE):
            return Refusal.ALREADY_ARMED
        if mode is Mode.PARKING:
            return Refusal.PARKING
        if not self.link_ok:
            return Refusal.LINK_DOWN
        expected = self.config.expected_firmware_version
        if expected is not None and self.firmware_version != expected:
            return Refusal.FIRMWARE_UNKNOWN
        measured = self.delivered_pose()
        if measured is None or not self._feedback_fresh(now_ns):
            return Refusal.NO_FEEDBACK
        if self.region.distance_outside(measured) > math.radians(self.config.start_tolerance_deg):
            return Refusal.OUTSIDE_ENVELOPE
        return self._heartbeat_refusal(now_ns)

    def _heartbeat_refusal(self, now_ns: int) -> Refusal | None:
        if not self.config.engage_heartbeat:
            return None
        last = self.heartbeat_ns
        if last is None or now_ns - last > self.config.engage_periods * self._engage_period_ns:
            return Refusal.NO_HEARTBEAT
        return None if self.heartbeat_engaged else Refusal.NOT_ENGAGED

    def _engage_mismatch(self, now_ns: int) -> str | None:
        """Why the supervisor's heartbeat does not allow the motion now (None: it does, or the
        check is off): absent for ``engage_periods`` periods, or "not engaged" for that many
        heartbeats (the first of them and ``engage_periods - 1`` periods more)."""
        cfg = self.config
        if not cfg.engage_heartbeat:
            return None
        period = self._engage_period_ns
        last = self.heartbeat_ns
        if last is None or now_ns - last > cfg.engage_periods * period:
            silent = "ever" if last is None else f"for {(now_ns - last) / 1e6:.0f} ms"
            return f"no engaged heartbeat from the supervisor {silent}"
        since = self._not_engaged_since_ns
        if since is not None and now_ns - since >= (cfg.engage_periods - 1) * period:
            return f"the supervisor has said 'not engaged' for {(now_ns - since) / 1e6:.0f} ms"
        return None

    def _stream_alive_at_next_slot(self, now_ns: int) -> bool:
        """The watchdog while frames go out, judged one slot ahead: the frame at the next write
        slot is a park frame if the slot after it would be past the deadline, so the first park
        frame goes out no later than ``watchdog_ms`` after the last valid command (the
        watchdog trips after between that less two frame periods and that less one of silence)."""
        last = self._last_valid_ns
        if last is None:
            return False
        if not self._emitting:
            return now_ns - last <= self._watchdog_ns
        return max(now_ns, self._next_frame_ns) + self._frame_ns - last <= self._watchdog_ns

    def _stream_alive(self, now_ns: int) -> bool:
        last = self._last_valid_ns
        return last is not None and now_ns - last <= self._watchdog_ns

    def _arming(self, now_ns: int) -> None:
        if now_ns - self._arm_ns > round(self.config.arming_timeout_s * NS_PER_S):
            self._transition(now_ns, Mode.SILENT, Reason.ARM_TIMEOUT)
            return
        start = self._stream_start_ns
        if start is None or not self._stream_alive(now_ns) or now_ns - start < self._arm_stream_ns:
            return
        measured = self.delivered_pose() if self._feedback_fresh(now_ns) else None
        if measured is None:
            return  # keep waiting for feedback (the arming timeout bounds this)
        if self.region.distance_outside(measured) > math.radians(self.config.start_tolerance_deg):
            self._transition(now_ns, Mode.SILENT, Reason.OUTSIDE_ENVELOPE)
            return
        # Bumpless start: the limiter and the ramp begin at rest where the seat is.
        self.limiter.reset(measured)
        self.ramp.reset(self.limiter.output)
        self._soft_prev_target = None
        self._soft_target_velocity = [0.0, 0.0, 0.0]
        self._emitting = True
        # The grid starts on the arrivals' phase (nothing written yet, so its first slot may come
        # anywhere within one): a command then waits about the margin for its slot from the first.
        target = self._phase_target_ns()
        self._next_frame_ns = now_ns if target is None else now_ns + (target - now_ns) % self._frame_ns
        self._steer_ns = 0
        self._transition(now_ns, Mode.SOFT_START, Reason.STREAM_STEADY)

    def _start_park(self, now_ns: int, *, fast: bool, reason: Reason, detail: str = "") -> None:
        if self.mode is Mode.ACTIVE:
            self.ramp.reset(self.limiter.rest_pose)  # from rest where the limiter is heading
        self._park_fast = fast
        self._transition(now_ns, Mode.PARKING, reason, detail)

    def _frame(self, now_ns: int, *, written: bool = True) -> None:
        """One frame period of motion: choose the reference for this mode, limit, record.
        ``written`` False: a slot stepped but not sent (the shell was late for it)."""
        cfg = self.config
        dt = self.limits.frame_period_s
        deg = self._deg
        mode = self.mode
        if mode is Mode.SOFT_START:
            target = self.envelope.target if self.envelope.target is not None else self.ramp.pose
            # Feed-forward the stream's own (smoothed) velocity so a moving stream can be caught.
            prev = self._soft_prev_target or target
            tv = self._soft_target_velocity
            tv = [0.8 * tv[i] + 0.2 * (target[i] - prev[i]) / dt for i in range(3)]
            self._soft_target_velocity = tv
            self._soft_prev_target = target
            ref = self.ramp.step(
                target, cfg.soft_rate_deg_s * deg, cfg.soft_accel_deg_s2 * deg, dt, (tv[0], tv[1], tv[2])
            )
            if self.ramp.distance(target) < cfg.soft_start_done_deg * deg:
                self._transition(now_ns, Mode.ACTIVE, Reason.SOFT_START_DONE)
        elif mode is Mode.ACTIVE:
            ref = self.envelope.target if self.envelope.target is not None else self.limiter.rest_pose
        elif mode is Mode.PARKING:
            if self._park_fast:
                rate, accel = cfg.watchdog_park_rate_deg_s, cfg.watchdog_park_accel_deg_s2
            else:
                rate, accel = cfg.park_rate_deg_s, cfg.park_accel_deg_s2
            ref = self.ramp.step(self._park_pose, rate * deg, accel * deg, dt)
        else:  # FAULT / ESTOP: controlled stop, then quiet
            ref = self._target_hold
        pose = self.envelope.limit(ref, contain=mode is Mode.ACTIVE)  # ramps are followed exactly
        counts = pose_to_counts(pose, self.kinematics)
        self.limited_pose = pose
        if written:
            self.motor_targets = counts
            self._sent_history.append((now_ns, counts))
            self.frames_sent += 1
        if mode is Mode.PARKING and self.limiter.stationary and self.ramp.distance(self._park_pose) == 0.0:
            self._emitting = False
            if self._return_to is not None:
                latched, reason, detail = self._return_to
                self._return_to = None
                self._transition(now_ns, latched, reason, detail)
            else:
                self._transition(now_ns, Mode.PARKED, Reason.PARK_DONE)
        elif mode in (Mode.FAULT, Mode.ESTOP) and self.limiter.stationary:
            self._emitting = False

    def _feedback_fresh(self, now_ns: int) -> bool:
        timeout = round(self.config.feedback_timeout_s * NS_PER_S)
        return all(fb.last_ns is not None and now_ns - fb.last_ns <= timeout for fb in self._feedback)

    def _check_feedback_fresh(self, now_ns: int) -> None:
        if not self._feedback_fresh(now_ns):
            self._fault(now_ns, FaultCode.FEEDBACK_LOST, "no read-back within the feedback timeout")

    def _on_position(self, now_ns: int, reply: smc3.PositionReply) -> None:
        index = self._motor_index(reply.motor)
        if index is None:
            return
        fb = self._feedback[index]
        cfg = self.config
        counts = float(reply.feedback_counts)  # 8 bit: the position lies in [counts, counts + 3]
        if fb.last_ns is not None and fb.outliers + 1 < cfg.feedback_outliers_to_accept:
            # No checksum on the wire: a reading further than the motor can have travelled since
            # the last one is a corrupt reply, not a position (it must never set a soft-start
            # origin). The same jump several times running is real (the seat is there).
            dt = max(0.0, (now_ns - fb.last_ns) / NS_PER_S)
            motor = self.kinematics.motors[index]
            reach = self.limits.motor_speed_max_deg_s * motor.counts_per_deg * dt + cfg.feedback_outlier_counts
            predicted = fb.x0 + fb.x1 * min(dt, 0.1)
            last = fb.reading if fb.reading is not None else counts
            if abs(counts - predicted) > reach and abs(counts - last) > reach:
                fb.outliers += 1
                self.feedback_outliers += 1
                return
        if fb.outliers:
            fb.last_ns = None  # the jump was real: start the filter again where the seat is
        fb.outliers = 0
        # A reply is judged only when it comes at the polls' own spacing. After a gap (a starved
        # loop, a serial path that stalled) the answers that waited in a buffer arrive together:
        # each says where the motor was when it answered, and the motor has moved on since. Read
        # as the present, the first of them set the "no progress" clock's reference to a stale
        # position, and a motor that had meanwhile run on towards an older target and had to
        # come back looked like one without power (the flood test latched motor_power_lost).
        # So: after a gap every clock starts afresh, the answers that come with it are not
        # judged, and the next one at the normal spacing is the first judged again.
        poll_ns = cfg.feedback_poll_period_s * NS_PER_S
        spacing = now_ns - fb.last_ns if fb.last_ns is not None else None
        if spacing is not None and spacing > 2.5 * poll_ns:
            fb.stall_since_ns = fb.track_since_ns = fb.mismatch_since_ns = None
        waited = spacing is not None and (spacing > 2.5 * poll_ns or spacing < 0.5 * poll_ns)
        fb.update(now_ns, counts)
        fb.reading = counts
        fb.firmware_target = reply.target_counts
        if waited:
            self.stale_replies += 1
            if (
                self._emitting
                and fb.judged_ns is not None
                and now_ns - fb.judged_ns > cfg.feedback_timeout_s * NS_PER_S
            ):
                # Answers keep coming, but only bunched: a seat that cannot be watched, like one
                # without read-back (else a link that only ever bunched would never be judged).
                self._fault(now_ns, FaultCode.FEEDBACK_LOST, "read-back only in bursts: nothing judged")
            return
        fb.judged_ns = now_ns
        if not self._emitting or self.motor_targets is None:
            fb.track_since_ns = fb.mismatch_since_ns = None
            self._check_driven(now_ns, index, fb)
            return
        cfg = self.config
        sent = self.motor_targets[index]
        motor = self.kinematics.motors[index]
        # The read-back target (8 bit) must match something we sent recently: no checksum on the wire.
        # Newest first, stopping at the first match (usually the last frame or the one before).
        sent_recently = matched = False
        for t, c in reversed(self._sent_history):
            if now_ns - t > 200_000_000:
                break  # appended in time order: the rest is older still
            sent_recently = True
            if abs(reply.target_counts - c[index]) <= cfg.target_mismatch_counts:
                matched = True
                break
        if sent_recently and not matched:
            fb.track_since_ns = None  # against a target we never sent, following means nothing
            if fb.mismatch_since_ns is None:
                fb.mismatch_since_ns = now_ns
            elif now_ns - fb.mismatch_since_ns > cfg.target_mismatch_time_s * NS_PER_S:
                self._fault(
                    now_ns,
                    FaultCode.TARGET_MISMATCH,
                    f"motor {motor.channel}: firmware holds {reply.target_counts}, sent {sent}",
                )
            return
        fb.mismatch_since_ns = None
        # Once the firmware holds something we sent, whether the motor follows it is judged against
        # that target, read in the same reply as the position (both 8 bit, one instant), not
        # against what we wrote last: a write the controller has not received yet (the serial
        # path late: a starved host, a pty behind a busy kworker) is not a motor that fails to
        # follow. (Judged against our last write, the flood test's seat latched FAULT.)
        error = counts - reply.target_counts
        if abs(error) > cfg.tracking_error_deg * motor.counts_per_deg:
            if fb.track_since_ns is None:
                fb.track_since_ns = now_ns
            elif now_ns - fb.track_since_ns > cfg.tracking_error_time_s * NS_PER_S:
                self._fault(
                    now_ns, FaultCode.TRACKING_ERROR, f"motor {motor.channel}: {error:+.0f} from the target it holds"
                )
        else:
            fb.track_since_ns = None
        self._check_driven(now_ns, index, fb)

    def _check_driven(self, now_ns: int, index: int, fb: _MotorFeedback) -> None:
        """Lost drive: far from the target the firmware holds, and not getting any closer.

        A driven motor closes on its target within its servo lag; one without power (the
        hardwired e-stop, a tripped supply or driver) or jammed stays where it is while the
        target moves on — and would jump there when the drive comes back. Speed-aware: the clock
        restarts whenever the motor has made a read-back step of progress, so a motor that is
        merely behind a fast command is never taken for one without power. A seat held still
        while the power is cut cannot be told from one with power; it also has nowhere to jump.
        """
        cfg = self.config
        reading = fb.reading + 1.5 if fb.reading is not None else None  # the 4-count step's centre
        # The target the firmware says it holds, read with the position (after a reset:
        # mid-travel). Not what we wrote last: a write still on its way (a late serial path) is
        # not a motor without power; the firmware holding something else is the mismatch check's.
        target = fb.firmware_target + 1.5 if fb.firmware_target is not None else None
        if reading is None or target is None or not self.link_ok:
            fb.stall_since_ns = None
            return
        error = target - reading
        if abs(error) <= cfg.motor_power_error_counts:
            # On target: the clock of "no progress" runs from here, so a cut while the cue moves
            # is caught 150 ms after the motor last did what it was told, not 150 ms after it
            # has fallen 12 counts behind.
            fb.stall_since_ns, fb.stall_pos = now_ns, reading
            return
        if fb.stall_since_ns is None or (reading - fb.stall_pos) * error >= cfg.motor_power_progress_counts * abs(
            error
        ):
            fb.stall_since_ns, fb.stall_pos = now_ns, reading  # (re)start: it is moving towards its target
            return
        if now_ns - fb.stall_since_ns >= cfg.motor_power_time_s * NS_PER_S:
            channel = self.kinematics.motors[index].channel
            self._fault(
                now_ns,
                FaultCode.MOTOR_POWER,
                f"motor {channel} is not following its target ({error:+.0f} counts for "
                f"{(now_ns - fb.stall_since_ns) / 1e6:.0f} ms): motor power cut, a tripped driver or a jam",
            )

    def _motor_index(self, firmware_motor: int) -> int | None:
        channel = "ABC"[firmware_motor - 1]
        for i, m in enumerate(self.kinematics.motors):
            if m.channel == channel:
                return i
        return None

    def delivered_pose(self) -> SeatPose | None:
        a, b, c = (fb.position for fb in self._feedback)
        if a is None or b is None or c is None:
            return None
        return counts_to_pose((a, b, c), self.kinematics)

    def snapshot(self, now_ns: int) -> SafetySnapshot:
        """The core's state now (built on request: most of the loop's ticks publish none)."""
        fbs = self._feedback
        return SafetySnapshot(
            time_ns=now_ns,
            mode=self.mode,
            commanded_pose=self.commanded_pose,
            limited_pose=self.limited_pose,
            delivered_pose=self.delivered_pose(),
            motor_targets=self.motor_targets,
            motor_feedback=(fbs[0].position, fbs[1].position, fbs[2].position),
            motor_velocity=(fbs[0].velocity, fbs[1].velocity, fbs[2].velocity),
            firmware_targets=(fbs[0].firmware_target, fbs[1].firmware_target, fbs[2].firmware_target),
            faults=tuple(self.faults),
            rejected=dict(self.gate.rejected),
            last_reason=self.last_reason,
            last_refusal=self.last_refusal,
            frames_sent=self.frames_sent,
            link_ok=self.link_ok,
            firmware_version=self.firmware_version,
            bad_reply_frames=self.parser.bad_frames,
        )
