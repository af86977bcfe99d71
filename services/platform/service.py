"""The platform actuator service: the shell around two pure objects.

* :class:`~drivesim.services.platform.selector.SourceSelector` decides which cueing instance is
  followed and hands out the command to follow at each write slot: use, crossfade, failover,
  refusal of a silent instance, fencing, frame order (its module says how).
* :class:`~drivesim.services.platform.core.SafetyController` runs the envelope's gate → clamp →
  limit chain on that command, the mode machine and the watchdog, and turns the result into
  SMC3 bytes on its own write grid (two slots per physics period).

This shell owns what they must not touch: the bus inputs and outputs, the serial link and the
port claim (injected, so replay and tests hand in their own), the clock (the runtime's, injected:
no ``time`` call here), the local e-stop signal handler (injected: which signal, or none) and the
schedule of its own ticks (one :class:`~drivesim.common.clock.RateKeeper`; while the write grid
runs, the slots' steps do the own ticks' work, see ``OWN_TICK_SLACK``).

Each command's source stamp (the sender's wall clock, ``stamp_ns``) is mapped onto this
process's monotonic clock at arrival, so the gate refuses commands stamped more than
``command_max_age_s`` ago or ``command_max_future_s`` ahead (R6). That assumes the hosts' wall
clocks agree to a few milliseconds (chrony, docs/two-machines.md); a host whose clock is off by
more than the tolerance has every command refused and counted (the seat never arms: it fails
still, and ``status`` says by how much the clocks differ). The arrival time is kept apart: the
write grid's phase and the liveness of a source run on this host's clock alone.

``command_frame`` in the state is the frame whose command the targets written in that step
came from (-1 when no targets were written, or they were not from a command).

Control operations: ``arm``, ``disarm``, ``park``, ``estop``, ``reset``, ``use`` {instance},
``reconnect`` {confirm}, ``tune``. A signal (SIGUSR1 unless another is injected) is a local
e-stop on the box (no network needed).

The serial port: opening it resets a stock SMC3 (the UNO's DTR line), and after its bootloader
the firmware drives every motor to mid-travel at full power. So the port is opened only at the
service's start (within ``port_wait_s``, and said loudly), kept open for the service's life, and
never reopened by the service itself: a link fault latches FAULT and the port stays closed until
the operator's ``reconnect`` (which says what the seat will do). A process restarted after its
predecessor died with the port open (launcher, systemd) does not open it either (see
``port_claim``). Whatever the port did, the first targets after an open hold the seat where it is
measured.

The engaged heartbeat (R13, ``engage_heartbeat`` = the supervisor's instance; "off" by default):
the supervisor (the experiment service) says ten times a second on
``experiment/<instance>/engaged`` whether the seat should be moving; the safety controller parks
a seat that moves against it, or without it, and refuses to arm. It is taken at every step and,
before an ``arm`` is judged, once more: a supervisor puts "engaged" just before it asks to arm.

Command sources are named by the key they arrive on (``cueing/<instance>/command``), never by
the payload, and at most ``MAX_SOURCES`` are tracked.

**A real rig needs a hardwired emergency stop that cuts motor power.** This service's e-stop is
a controlled stop in software. Stock SMC3 firmware holds its last target for 15 s and never
parks by itself: if this process dies, the seat stays where it was last sent.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivesim.common.bus import LogLimiter, Received
from drivesim.common.clock import Clock, RateKeeper, SystemClock
from drivesim.common.config import ConfigError, Params, param
from drivesim.common.messages import EngagedHeartbeat, Message, PlatformCommand, PlatformEvent, PlatformMode
from drivesim.common.messages import PlatformState as PlatformStateMsg
from drivesim.common.messages import Pose as PoseMsg
from drivesim.common.percentile import percentile
from drivesim.common.runtime import ControlError, Core, Inbox, Input, Output
from drivesim.common.topics import FRAME_RATE_HZ, check_name
from drivesim.services.platform import smc3
from drivesim.services.platform.core import Mode, Reason, Refusal, SafetyConfig, SafetyController, SafetySnapshot
from drivesim.services.platform.envelope import EnvelopeConfigError, EnvelopeLimits, PoseCommand
from drivesim.services.platform.kinematics import KinematicsConfig, KinematicsConfigError, SeatPose
from drivesim.services.platform.port_claim import PortClaim
from drivesim.services.platform.selector import MAX_SOURCES, SelectorEvent, SourceSelector
from drivesim.services.platform.serial_link import BAUDRATE, SerialLink

__all__ = ["MAX_SOURCES", "PlatformParams", "PlatformService"]

log = logging.getLogger("drivesim.platform")

DEFAULT_PORT = "/tmp/drivesim-smc3"  # where the embedded default's emulator links its pty
STOP_PARK_MAX_S = 15.0  # a park at stop runs to the end, within this (from 9° at 3°/s: ~4 s)
OPEN_WARNING = (
    "opening {port}: a stock SMC3 (Arduino UNO) resets when its port opens and, after its "
    "bootloader, drives every motor to mid-travel at full power before drivesim can hold it. "
    "Nobody should be seated when the platform service starts or reconnects, unless the board's "
    "reset-on-open is disabled in hardware (docs/platform.md)."
)
# Commands waiting in Zenoh's ring between two takes (≤ one slot, 5.6 ms at 90 Hz): 256 is a
# rate of 46 000/s before the oldest are dropped, and bounds what a flood can make it hold.
COMMAND_QUEUE = 256
# While frames go out on the write grid, an own tick is left to the next write slot's step when
# that slot is due within this share of a tick period after the tick: a slot's step does all an
# own tick does (watchdog, feedback poll and read, e-stop, link, heartbeat), and the own ticks
# then count from each step that did. At 90 Hz (slots 5.6 ms apart, ticks 5 ms) the loop wakes
# once a slot instead of for both unaligned grids (~370 wake-ups a second, 180 with this); the
# steps stay at most 1.25 tick periods apart (6.25 ms at 200 Hz) while the grid runs. The
# watchdog is judged one slot ahead at the slots themselves (core), so this moves no park frame.
OWN_TICK_SLACK = 0.25
_FOLLOWING = (Mode.SOFT_START, Mode.ACTIVE)
# What an operator reads after "arm refused: ...": the cause and what to do.
REFUSAL_HELP = {
    Refusal.FAULT_LATCHED: "a fault or e-stop is latched; 'drivesim platform reset', then arm",
    Refusal.ALREADY_ARMED: "already arming or moving",
    Refusal.NOT_ARMED: "the seat is not armed",
    Refusal.PARKING: "the seat is parking; arm again once it is parked",
    Refusal.LINK_DOWN: "the serial port to the SMC3 controller is not open: check serial_port, the cable and "
    "the controller's power, or run the emulator where there is no controller",
    Refusal.NO_FEEDBACK: "no motor read-back from the controller yet; wait a moment, or check the cable",
    Refusal.FIRMWARE_UNKNOWN: "the controller has not answered the firmware version query yet",
    Refusal.OUTSIDE_ENVELOPE: "the measured seat position is outside the safety envelope; move it by hand "
    "or check the calibration",
    Refusal.MOVING: "the seat is still stopping; reset once it is still",
    Refusal.NOTHING_TO_RESET: "no fault or e-stop to reset",
    Refusal.NOT_ENGAGED: "the supervisor says the seat should not move now (no session is running, or its step "
    'parks the seat); arm when the session\'s step wants the seat, or set engage_heartbeat = "off" on a rig '
    "run by hand",
    Refusal.NO_HEARTBEAT: "no engaged heartbeat from the supervisor within 3 periods: start it (drivesim "
    'experiment run), or set engage_heartbeat = "off" on a rig run by hand',
}
ENGAGE_OFF = "off"
_INSTANCE_IN_KEY = "/cueing/"


class PortHolder(Protocol):
    """Who else may hold the serial port (:class:`PortClaim`; replay and tests inject their own)."""

    def orphaned_by(self) -> int | None: ...

    def claim(self) -> None: ...

    def release(self) -> None: ...


@dataclass
class PlatformParams(Params):
    serial_port: str = param(DEFAULT_PORT, "serial device of the SMC3 controller (or the emulator's link)", live=False)
    baudrate: int = param(BAUDRATE, "serial speed", live=False)
    frame_rate_hz: float = param(
        FRAME_RATE_HZ, "physics frame rate the platform serves; frames are written on a grid of twice this rate",
        unit="Hz", min=20.0, max=1000.0, live=False,
    )  # fmt: skip
    tick_hz: float = param(200.0, "own tick rate for the watchdog, parking and feedback polls", unit="Hz",
                           min=200.0, max=2000.0, live=False)  # fmt: skip
    watchdog_ms: float = param(100.0, "no valid command for this long: park", unit="ms", min=20.0, max=200.0,
                               live=False)  # fmt: skip
    port_wait_s: float = param(
        15.0, "at start, how long to keep trying to open the serial port (the controller or the emulator may "
        "still be starting); afterwards only 'drivesim platform reconnect' opens it", unit="s", min=0.0,
        max=600.0, live=False,
    )  # fmt: skip
    claim_dir: str = param(
        "", "folder of the file that tells a restarted platform its predecessor died with the port open "
        "('' = $XDG_RUNTIME_DIR, /run/drivesim or /tmp)", live=False,
    )  # fmt: skip
    active: str = param("study", "cueing instance followed at start")
    standby: str = param("", "cueing instance to fail over to ('' = park instead)")
    crossfade_s: float = param(1.0, "duration of a switch between cueing instances", unit="s", min=0.0, max=10.0)
    failover_missed_frames: int = param(5, "physics frames without a command from the active instance "
                                        "before failing over", min=1, max=50)  # fmt: skip
    state_rate_hz: float = param(50.0, "platform state rate when no command arrives", unit="Hz", min=1.0, max=200.0)
    engage_heartbeat: str = param(
        ENGAGE_OFF, "the supervisor whose engaged heartbeat (experiment/<instance>/engaged, 10 Hz) must allow "
        "the motion: an experiment instance, or 'off' on a rig without a supervisor (R13)", live=False,
    )  # fmt: skip
    limits: dict[str, Any] = field(
        default_factory=dict,
        metadata={"doc": "envelope limits, only ever narrower than the H3 mechanics", "live": False},
    )
    kinematics: dict[str, Any] = field(
        default_factory=dict, metadata={"doc": "geometry and per-motor calibration", "live": False}
    )

    def check(self) -> None:
        if self.engage_heartbeat != ENGAGE_OFF:
            try:
                check_name(self.engage_heartbeat, "supervisor instance")
            except ValueError as exc:
                raise ConfigError(f"{exc}, or '{ENGAGE_OFF}'", "engage_heartbeat") from None
        safety_config(self)  # raises ConfigError for bad limits or geometry

    def safety_config(self) -> SafetyConfig:
        return safety_config(self)


def safety_config(p: PlatformParams) -> SafetyConfig:
    # The safety controller writes on its own grid of two slots per physics period, so the envelope's per-frame
    # bounds are computed for half a period: a command waits at most half a frame for its slot,
    # and a frame that came late (jitter) is written at the next slot while the one after it still
    # gets its own, so no frame is lost and no backlog of latency builds up.
    limits = {"frame_period_s": max(0.001, min(0.05, 0.5 / p.frame_rate_hz)), **p.limits}
    try:
        return SafetyConfig(
            limits=EnvelopeLimits.from_mapping(limits),
            kinematics=KinematicsConfig.from_mapping(p.kinematics),
            watchdog_ms=p.watchdog_ms,
            engage_heartbeat=p.engage_heartbeat != ENGAGE_OFF,
        )
    except (EnvelopeConfigError, KinematicsConfigError, TypeError) as exc:
        raise ConfigError(str(exc), "limits" if isinstance(exc, EnvelopeConfigError) else "kinematics") from None


def _pose_msg(p: SeatPose | None) -> PoseMsg:
    if p is None:
        return PoseMsg(pitch=0.0, roll=0.0, yaw=0.0)
    return PoseMsg(pitch=p[0], roll=p[1], yaw=p[2])


class PlatformService(Core):
    service = "platform"
    realtime_priority = 12  # the safety loop: its watchdog and the serial write come first
    params_type = PlatformParams
    watch_services = ("cueing",)
    clock: Clock  # never None here: __init__ falls back to the system clock

    def __init__(
        self,
        params: Params,
        instance: str = "main",
        *,
        link: SerialLink | None = None,
        claim: PortHolder | None = None,
        clock: Clock | None = None,
        estop_signal: signal.Signals | None = signal.SIGUSR1,
    ) -> None:
        """``link``, ``claim`` and ``clock`` default to the real port, its claim file and the
        system clock (a shell that runs this core injects its own clock); ``estop_signal`` is
        the local e-stop's signal, installed at start from the main thread (None: none)."""
        super().__init__(params, instance)
        p = self.p
        self.config = p.safety_config()
        self.clock = clock if clock is not None else SystemClock()
        self.safety: SafetyController | None = None
        self.link = link if link is not None else SerialLink(p.serial_port, baudrate=p.baudrate, timeout_s=0.0)
        self.claim: PortHolder = claim if claim is not None else PortClaim(p.serial_port, p.claim_dir or None)
        self.estop_signal = estop_signal
        self.selector = SourceSelector(
            p.active,
            standby=p.standby,
            crossfade_s=p.crossfade_s,
            frame_rate_hz=p.frame_rate_hz,
            failover_missed_frames=p.failover_missed_frames,
            command_max_age_s=self.config.limits.command_max_age_s,
            counters=self.counters,
        )
        self._open_until_ns = 0  # at start: keep trying to open the port until then
        self._port_opened = False  # opened once in this process (after that only the operator reopens)
        self._next_open_ns = 0
        # The own ticks (watchdog, parking, feedback polls) on an absolute grid: a late step does
        # not push the next one back (the grid starts at start()).
        self._ticks = RateKeeper(p.tick_hz, clock=None)
        self._next_tick = 0
        self._error_log = LogLimiter()  # step failures: the first few with their traceback, then every hundredth
        self._tick_slack_ns = round(OWN_TICK_SLACK * self._ticks.period_ns)
        self._ticks_on_slots = False  # the own ticks count from the last step (the write grid runs)
        # A state goes out with every step that takes a command or writes the platform's own
        # motion, and at least this often otherwise (a timeout since the last one, not a schedule).
        self._state_period_ns = round(1e9 / p.state_rate_hz)
        self._next_state_ns = 0
        self._arrival_to_write_ns: deque[int] = deque(maxlen=16384)
        self._source_clock_offset_ns: dict[str, int] = {}  # sender stamp minus our wall clock, at arrival
        self._now_ns = 0
        self._link_was_ok = False
        self._estop_requested = threading.Event()
        self._out: list[tuple[str, Message]] = []
        # The inbox of the last step (the shell keeps one), to take the newest heartbeat before
        # an arm; and the heartbeat taken last, so one taken there is not handed in twice.
        self._inbox: Inbox | None = None
        self._heartbeat_taken: Received[EngagedHeartbeat] | None = None

    @property
    def p(self) -> PlatformParams:
        assert isinstance(self.params, PlatformParams)
        return self.params

    @property
    def active(self) -> str:
        return self.selector.active

    @property
    def term(self) -> int:
        return self.selector.term

    def inputs(self) -> dict[str, Input]:
        return {
            # Pulled, not pushed: nothing of this process runs in Zenoh's threads when a command
            # arrives, so a flood of junk on the command keys (anyone may put on an open rig) is
            # never decoded there, holding the interpreter lock the watchdog's loop needs. The
            # loop takes what waits at each write slot and own tick (the write waits for its slot
            # anyway). Each arrival is stamped as it comes (nothing else runs then): the write
            # grid's phase follows the arrivals, and a take's time would only show the grid.
            "commands": Input("platform_command", mode="queue", pull=True, stamp_arrival=True, maxlen=COMMAND_QUEUE),
            # Only the newest frame number, for failover: read after the write (pull), so the
            # state that wakes cueing for this frame does not also wake this process.
            "vehicle": Input("vehicle_state", mode="latest", pull=True),
            # The supervisor's engaged heartbeat (R13): its key names the supervisor; pulled at
            # each step (only the newest counts). Declared with the check off too (never read then).
            "engaged": Input("engaged_heartbeat", mode="latest", pull=True, values=self._supervisor_key()),
        }

    def _supervisor_key(self) -> dict[str, str]:
        name = self.p.engage_heartbeat
        return {} if name == ENGAGE_OFF else {"instance": name}

    def _take_heartbeat(self, inbox: Inbox | None, now_ns: int) -> None:
        if inbox is None or not self.config.engage_heartbeat or self.safety is None:
            return
        item = inbox.fresh("engaged")
        if item is None or item is self._heartbeat_taken:
            return
        self._heartbeat_taken = item
        self.safety.heartbeat(now_ns, bool(item.msg.engaged))

    def outputs(self) -> dict[str, Output]:
        # The state is recorded and must not be dropped, but this loop runs the watchdog: its
        # puts (which block on a congested link) go out from a thread of their own.
        return {
            "state": Output("platform_state", own_thread=True),
            "events": Output("platform_events", own_thread=True),
        }

    def request_estop(self) -> None:
        """A local e-stop from any thread or a signal handler; taken at the next tick."""
        self._estop_requested.set()

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        self.safety = safety = SafetyController(self.config, now_ns)
        lim = self.config.limits
        log.info(
            "envelope limits %s (pitch %g..%g°, roll ±%g°, yaw ±%g°, %g°/s, %g°/s², %g°/s³)", lim.fingerprint(),
            lim.pitch_min_deg, lim.pitch_max_deg, lim.roll_max_deg, lim.yaw_max_deg, lim.rate_max_deg_s,
            lim.accel_max_deg_s2, lim.jerk_max_deg_s3,
        )  # fmt: skip
        if self.estop_signal is not None and threading.current_thread() is threading.main_thread():
            signal.signal(self.estop_signal, lambda *_: self.request_estop())
        safety.link_ok = False
        orphaned = self.claim.orphaned_by()
        if orphaned is not None:
            # Restarted after a crash (launcher, systemd): the seat may be occupied and tilted.
            self.last_error = (
                f"serial port {self.p.serial_port} left open by a platform process that ended (pid {orphaned}); "
                "not opening it by itself: check the seat, then 'drivesim platform reconnect'"
            )
            log.error("%s", self.last_error)
        else:
            log.warning(OPEN_WARNING.format(port=self.p.serial_port))
            self._open_until_ns = now_ns + round(self.p.port_wait_s * 1e9)
            self._try_open(now_ns)
        self._ticks = RateKeeper(self.p.tick_hz, clock=None, start_ns=now_ns)
        self._next_tick = now_ns
        self._ticks_on_slots = False
        return self._drain_transitions(safety.step(now_ns, None))

    def _try_open(self, now_ns: int) -> bool:
        safety = self.safety
        assert safety is not None
        if not self.link.open():
            self.last_error = f"serial: {self.link.fault}"
            return False
        self.claim.claim()
        self._port_opened = self._link_was_ok = True
        self._open_until_ns = 0
        self.last_error = ""
        safety.link_restored(now_ns)
        log.info("serial port %s open (HUPCL cleared: %s)", self.p.serial_port, self.link.hupcl_cleared)
        return True

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        # Stock firmware would hold the last target: park before letting go. No more commands
        # are taken, so the watchdog parks a following seat at its fast rate (≤ 10°/s); a park
        # already running (an operator's, ≤ 3°/s) goes on as it is. This loop runs on the
        # injected clock (in real time on a rig: the seat moves in real time), and it is never
        # cut short while the seat is still on its way down (bounded only by STOP_PARK_MAX_S).
        out: list[tuple[str, Message]] = []
        safety = self.safety
        moving = (Mode.SOFT_START, Mode.ACTIVE, Mode.PARKING)
        if safety is not None and safety.mode in moving:
            clock = self.clock
            deadline = clock.now_ns() + round(STOP_PARK_MAX_S * 1e9)
            while safety.mode in moving and clock.now_ns() < deadline:
                clock.sleep_until(clock.now_ns() + self._ticks.period_ns)
                out.extend(self._tick(clock.now_ns(), None))
            if safety.mode in moving:
                log.warning("stopped before the seat was parked (mode %s)", safety.mode.value)
        self.link.close()
        self.claim.release()
        return out

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        slot = self.safety.next_write_ns() if self.safety is not None else None  # the next write slot
        if slot is None:
            return self._next_tick
        if slot <= self._next_tick + self._tick_slack_ns:
            return slot  # its step does the own tick's work too (OWN_TICK_SLACK)
        return self._next_tick

    # -- the step ----------------------------------------------------------------------------

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        try:
            return self._step(now_ns, inbox)
        except Exception as exc:
            # Whatever went wrong in this loop, the seat must not be left to the firmware's hold:
            # the safety controller parks it (if it moves) and latches; its own ticks keep running here.
            self.counters.add("step_errors")
            self.last_error = f"step: {type(exc).__name__}: {exc}"
            if self._error_log.should_log("step"):  # a fault that repeats each step is logged, not formatted each time
                log.exception("platform step failed (%d so far); parking", self.counters.get("step_errors"))
            safety = self.safety
            if safety is None:
                return []
            safety.internal_error(now_ns, self.last_error)
            try:
                return self._tick(now_ns, None)
            except Exception:
                if self._error_log.should_log("tick"):
                    log.exception("platform tick failed too")
                return self._drain_transitions(safety.step(now_ns, None))
            finally:
                # The step that failed never scheduled the next own tick: without this the loop
                # would wake at once, fail again and spin at real-time priority, starving the
                # kernel's serial work on that core (and with it the read-back the park needs).
                self._schedule_own_tick(now_ns)

    def _following(self) -> bool:
        return self.safety is not None and self.safety.mode in _FOLLOWING

    def _step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        safety = self.safety
        assert safety is not None
        self._now_ns = now_ns
        self._inbox = inbox
        self._take_heartbeat(inbox, now_ns)
        # The senders' stamps are wall clock; the gate judges them on our monotonic clock.
        wall_minus_mono = self.clock.wall_ns() - self.clock.now_ns()
        selector = self.selector
        for item in inbox.queued("commands"):
            msg: PlatformCommand = item.msg
            name = _instance_of(item.key)
            if msg.instance != name:
                self.counters.add("commands_instance_mismatch")  # the key names the source, not the payload
            source_stamp_ns = msg.stamp_ns - wall_minus_mono
            self._source_clock_offset_ns[name] = source_stamp_ns - item.recv_ns
            selector.receive(
                name,
                msg.frame,
                SeatPose(msg.pose.pitch, msg.pose.roll, msg.pose.yaw),
                source_stamp_ns=source_stamp_ns,
                received_ns=item.recv_ns,
                following=self._following(),
            )
        if len(self._source_clock_offset_ns) > MAX_SOURCES:
            self._source_clock_offset_ns = {
                k: v for k, v in self._source_clock_offset_ns.items() if k in selector.sources
            }
        selector.check_failover(now_ns, following=self._following())
        # The oldest frame the seat has not had yet from the instance we follow, once the
        # safety controller may write (also right after a switch or a failover: the new
        # instance's frames the seat has not had go out at once, so no frame is skipped).
        command = selector.next_command(now_ns, following=self._following(), slot_due=safety.slot_due(now_ns))
        if command is None and now_ns < self._next_tick and not safety.slot_due(now_ns):
            # A command that waits for its write slot: kept, and nothing else to do until the
            # slot or the next own tick.
            self._note_physics_frame(inbox)
            return self._drain_selector([])
        out = self._tick(now_ns, command)
        self._schedule_own_tick(now_ns)
        self._note_physics_frame(inbox)
        return out

    def _schedule_own_tick(self, now_ns: int) -> None:
        """After a step that did an own tick's work: when the next one is due."""
        assert self.safety is not None
        period = self._ticks.period_ns
        if self.safety.next_write_ns() is not None:
            # The write grid runs: every step does the tick's work, so the next own tick is due a
            # period after this one, and next_wakeup_ns leaves it to a slot within the slack.
            self._next_tick = now_ns + period
            self._ticks_on_slots = True
            return
        if self._ticks_on_slots:
            # The grid has stopped (parked, a stop settled): the absolute grid again, from here.
            self._ticks_on_slots = False
            self._ticks = RateKeeper(self.p.tick_hz, clock=None, start_ns=now_ns)
            self._next_tick = now_ns
        if now_ns >= self._next_tick:
            self._next_tick = self._ticks.take(now_ns).deadline_ns + period

    def _note_physics_frame(self, inbox: Inbox) -> None:
        # After the write: the next step's failover check sees physics at most one step older.
        vehicle = inbox.fresh("vehicle")
        if vehicle is not None:
            self.selector.physics_frame(vehicle.msg.frame)

    def alive_changed(self, service: str, instance: str, alive: bool, now_ns: int) -> None:
        if service == "cueing":
            self.selector.liveness(instance, alive, now_ns)
            self._out = self._drain_selector(self._out)

    def _tick(self, now_ns: int, command: PoseCommand | None) -> list[tuple[str, Message]]:
        safety = self.safety
        assert safety is not None
        sent_before, accepted_before = safety.frames_sent, safety.gate.accepted
        if self._estop_requested.is_set():
            self._estop_requested.clear()
            safety.estop(now_ns)
            log.warning("local e-stop (signal)")
        self._service_link(now_ns)
        result = safety.step(now_ns, command)
        wrote_target = safety.frames_sent != sent_before
        # The targets come from this command if the gate took it and this step wrote them.
        from_command = command is not None and wrote_target and safety.gate.accepted != accepted_before
        command_frame = command.frame if command is not None and from_command else -1
        write_ns = 0
        if result.serial is not None and self.link.is_open:
            if self.link.write(result.serial):
                write_ns = self.clock.wall_ns()  # when the bytes went out (the state's write stamp)
                self.counters.add("serial_writes")
                if from_command and command is not None:
                    # Arrival in this process (monotonic receive time) to bytes written.
                    self._arrival_to_write_ns.append(self.clock.now_ns() - command.received_ns)
            else:
                self._lost_link(now_ns)
        # The state as this step and its write left it (before the feedback read below), built
        # only when it goes out, and after the bytes: it is not on the command's path. It goes out
        # with each command taken and each write of the platform's own motion (soft start, park),
        # not with the writes between two commands while following (the second slot of each
        # frame): those carried nothing new a reader uses, and cost the platform and every
        # subscriber (the recorder) a message each, 90 a second.
        between_commands = command is None and safety.mode is Mode.ACTIVE
        publish = command is not None or (write_ns != 0 and not between_commands) or now_ns >= self._next_state_ns
        state = safety.snapshot(now_ns) if publish else None
        # Feedback after the write: it watches the motors and never shapes the command going out.
        data = self.link.read() if self.link.is_open else b""
        if data:
            safety.feed_serial(now_ns, data)
        safety.look_at_phase()  # the write grid's occasional look, after the bytes (see there)
        out = self._drain_transitions(result)
        if state is not None:
            out.append(("state", self._state_msg(state, command, write_ns, command_frame)))
            self._next_state_ns = now_ns + self._state_period_ns
        return out

    def _service_link(self, now_ns: int) -> None:
        safety = self.safety
        assert safety is not None
        if self.link.is_open:
            return
        if self._link_was_ok:
            self._lost_link(now_ns)  # latched; the port stays closed until the operator reconnects
        elif not self._port_opened and now_ns < self._open_until_ns and now_ns >= self._next_open_ns:
            # Still in the start-up window (the controller or the emulator was not there yet).
            self._next_open_ns = now_ns + 200_000_000
            self._try_open(now_ns)

    def _lost_link(self, now_ns: int) -> None:
        safety = self.safety
        assert safety is not None
        self._link_was_ok = False
        detail = str(self.link.fault)
        self.last_error = f"serial: {detail}"
        self.counters.add("serial_faults")
        safety.link_fault(now_ns, detail)
        # Closed for good: reopening is the operator's decision (reconnect). The claim stays, so a
        # process restarted after this one does not reopen it either.
        self.link.close()
        log.error("serial link lost: %s; the port stays closed until 'drivesim platform reconnect'", detail)

    def _mode(self) -> PlatformMode:
        return self.safety.mode if self.safety else PlatformMode.SILENT

    # -- messages --------------------------------------------------------------------------------

    def take_outputs(self) -> list[tuple[str, Message]]:
        out, self._out = self._drain_selector(self._out), []
        return out

    def _drain_selector(self, out: list[tuple[str, Message]]) -> list[tuple[str, Message]]:
        """The selector's events as platform events (the mode is this service's to add)."""
        for ev in self.selector.take_events():
            out.append(("events", self._selector_event(ev)))
        return out

    def _selector_event(self, ev: SelectorEvent) -> PlatformEvent:
        if ev.reason == "cueing_lost":
            self.last_error = f"{ev.detail}; no live standby, the watchdog parks"
            log.warning("%s", self.last_error)
        else:
            log.info("following cueing/%s (term %d): %s", ev.instance, ev.term, ev.detail)
        mode = self._mode()
        return PlatformEvent(from_mode=mode, to_mode=mode, reason=ev.reason, detail=ev.detail)

    def _drain_transitions(self, result: Any) -> list[tuple[str, Message]]:
        out, self._out = self._drain_selector(self._out), []
        for t in result.transitions:
            if t.old is None:
                continue
            out.append(
                (
                    "events",
                    PlatformEvent(from_mode=t.old, to_mode=t.new, reason=t.reason.value, detail=t.detail),
                )
            )
            level = logging.WARNING if t.reason is Reason.ENGAGE_MISMATCH else logging.INFO
            log.log(level, "mode %s -> %s (%s) %s", t.old.value, t.new.value, t.reason.value, t.detail)
        return out

    def _state_msg(
        self, s: SafetySnapshot, command: PoseCommand | None, write_ns: int, command_frame: int
    ) -> PlatformStateMsg:
        feedback = tuple(round(v) if v is not None else -1 for v in s.motor_feedback)
        return PlatformStateMsg(
            frame=command.frame if command is not None else self.selector.latest_physics_frame,
            mode=s.mode,
            commanded=_pose_msg(s.commanded_pose),
            limited=_pose_msg(s.limited_pose),
            delivered=_pose_msg(s.delivered_pose),
            motor_targets=s.motor_targets or (-1, -1, -1),
            motor_feedback=(feedback[0], feedback[1], feedback[2]),
            faults=[f.value for f in s.faults],
            active_source=self.selector.active,
            active_term=self.selector.term,
            crossfade=self.selector.crossfade(),
            write_stamp_ns=write_ns,
            command_frame=command_frame if write_ns and s.mode in _FOLLOWING else -1,
            link_ok=s.link_ok,
            rejected={r.value: n for r, n in s.rejected.items() if n},
        )

    # -- control ---------------------------------------------------------------------------------

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        safety = self.safety
        assert safety is not None
        # The transitions these cause are published with the next step (within 1.25/tick_hz).
        if op in ("arm", "disarm", "reset", "park"):
            if op == "arm":
                self._take_heartbeat(self._inbox, now_ns)  # one put just before this request counts
            refusal = getattr(safety, op)(now_ns)
            if refusal is not None:
                raise ControlError(f"{op} refused: {refusal.value} ({REFUSAL_HELP[refusal]})")
            return {"mode": safety.mode.value}
        if op == "estop":
            safety.estop(now_ns)
            return {"mode": safety.mode.value}
        if op == "use":
            instance = str(args.get("instance", ""))
            self._check_followable(instance, now_ns)
            self.selector.use(instance, now_ns, "operator request")
            return {"active": self.selector.active, "term": self.selector.term}
        if op == "reconnect":
            return self._reconnect(args, now_ns)
        if op == "tune":
            return self._tune(args)
        if op == "state":
            return {"mode": safety.mode.value, "active": self.selector.active, "term": self.selector.term}
        raise ControlError(
            f"unknown operation {op!r}; platform knows arm, disarm, park, estop, reset, use, reconnect, tune, state"
        )

    def _check_followable(self, instance: str, now_ns: int) -> None:
        """Only an instance that is live and publishing may be followed (``use`` and ``active``)."""
        refusal = self.selector.refusal(instance, now_ns)
        if refusal is not None:
            raise ControlError(refusal)

    def check_params(self, values: dict[str, Any], now_ns: int) -> None:
        if "active" in values and self._following():
            # Mid-motion, 'active' is a switch like 'use': to an instance that is not there it
            # would park the seat. At rest it only names who is followed after the next arm.
            self._check_followable(str(values["active"]), now_ns)

    def _reconnect(self, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        """Open the serial port again: the operator's decision, told what the seat will do."""
        if self.link.is_open:
            raise ControlError("the serial port is open; nothing to reconnect")
        if args.get("confirm") is not True:
            raise ControlError(
                OPEN_WARNING.format(port=self.p.serial_port) + " The seat is then held where it is measured."
                " Repeat with confirm (drivesim platform reconnect --yes)."
            )
        if not self._try_open(now_ns):
            raise ControlError(f"could not open {self.p.serial_port}: {self.link.fault}")
        safety = self.safety
        assert safety is not None
        latched = safety.mode in (Mode.FAULT, Mode.ESTOP)
        return {
            "link": "open",
            "mode": safety.mode.value,
            "seat": "held where it is measured once the controller answers"
            + ("; the fault is still latched: reset, then arm" if latched else "; arm to move"),
        }

    def _tune(self, args: dict[str, Any]) -> dict[str, Any]:
        """Write PID gains, PWM limits, clip/cutoff and dead zone to the firmware, read them back,
        and save them to EEPROM only if asked (``save`` true) and they read back as written."""
        safety = self.safety
        assert safety is not None
        if safety.mode not in (Mode.SILENT, Mode.PARKED):
            raise ControlError(
                f"tune only while the seat is silent or parked (now {safety.mode.value}); disarm or reset first"
            )
        values = dict(args)
        motors = values.pop("motors", [1, 2, 3])
        save = values.pop("save", False)
        if not isinstance(save, bool):
            raise ControlError(f"save must be true or false, got {save!r}")
        if not isinstance(motors, list) or not motors or not all(m in (1, 2, 3) for m in motors):
            raise ControlError("motors must be a list of 1, 2, 3")
        try:
            tuning = smc3.MotorTuning(**values)
        except (TypeError, ValueError) as exc:
            raise ControlError(f"bad tuning: {exc}") from None
        if tuning.pwm_min > tuning.pwm_max:
            raise ControlError(f"pwm_min {tuning.pwm_min} is above pwm_max {tuning.pwm_max}")
        if tuning.cutoff_min >= tuning.clip_min:
            raise ControlError(
                f"cutoff_min {tuning.cutoff_min} must be below clip_min {tuning.clip_min}: the cut-off band must "
                "be wider than the clip band, or a target at the clip edge disables its motor"
            )
        assumed = self.config.firmware_clip_min
        if tuning.clip_min > assumed:
            raise ControlError(
                f"clip_min {tuning.clip_min} is narrower than the {assumed} the platform keeps its targets inside "
                "(kinematics, firmware_clip_min): the firmware would clamp targets the envelope allows"
            )
        if not self.link.is_open:
            raise ControlError("the serial link is down")
        safety.parameter_replies.clear()
        frames = b"".join(smc3.encode_tuning(m, tuning) + smc3.encode_tuning_reads(m) for m in motors)
        if not self.link.write(frames):
            raise ControlError("the serial link is down")
        read_back = self._await_parameters(motors, timeout_s=0.5)
        wrong = {m: t for m, t in read_back.items() if t != tuning}
        if len(read_back) < len(motors) or wrong:
            missing = [m for m in motors if m not in read_back]
            raise ControlError(
                "tuning did not read back as written"
                + (f"; no answer for motors {missing}" if missing else "")
                + "".join(f"; motor {m} holds {t}" for m, t in wrong.items())
                + ": nothing saved"
            )
        if save and not self.link.write(smc3.SAVE_EEPROM):
            raise ControlError("the serial link went down before saving")
        fields = tuning.__dataclass_fields__
        return {"motors": motors, "saved": save, "verified": True, "sent": {k: getattr(tuning, k) for k in fields}}

    def _await_parameters(self, motors: list[int], timeout_s: float) -> dict[int, smc3.MotorTuning]:
        """Read the port until every motor's parameters have answered (the seat is still: only
        SILENT or PARKED come here, so the short wait holds no motion)."""
        safety = self.safety
        assert safety is not None
        clock = self.clock
        deadline = clock.now_ns() + round(timeout_s * 1e9)
        found: dict[int, smc3.MotorTuning] = {}
        while True:
            data = self.link.read()
            if data:
                safety.feed_serial(clock.now_ns(), data)
            for m in motors:
                if m not in found:
                    with contextlib.suppress(smc3.Smc3Error, ValueError):
                        found[m] = smc3.decode_tuning(m, safety.parameter_replies)
            if len(found) == len(motors) or clock.now_ns() >= deadline:
                return found
            clock.sleep_until(clock.now_ns() + 2_000_000)

    def params_changed(self, changed: dict[str, Any]) -> None:
        p = self.p
        sel = self.selector
        sel.standby, sel.crossfade_s, sel.failover_missed_frames = p.standby, p.crossfade_s, p.failover_missed_frames
        if "active" in changed:
            sel.use(p.active, self._now_ns, "params.set active")
            self._out = self._drain_selector(self._out)
        self._state_period_ns = round(1e9 / p.state_rate_hz)

    def status_detail(self) -> dict[str, Any]:
        safety = self.safety
        return {
            "mode": safety.mode.value if safety else "starting",
            "reason": safety.last_reason.value if safety else "",
            "active": self.selector.active,
            "term": self.selector.term,
            "standby": self.p.standby,
            "link_ok": self.link.is_open,
            "port_opens": self.link.opens,
            "sources": {
                k: {
                    "frame": v.frame,
                    "alive": v.alive,
                    # its stamps against this host's clock at arrival (R6: must stay within ±50 ms)
                    "clock_offset_ms": self._source_clock_offset_ns.get(k, 0) / 1e6,
                }
                for k, v in self.selector.sources.items()
            },
            "frames_sent": safety.frames_sent if safety else 0,
            # Read-back answers set aside (a corrupt reply further than a motor can travel;
            # answers bunched after a stalled serial path, not judged): a rising count says the
            # host or the cable is losing the controller before any fault does.
            "read_back": {
                "outliers": safety.feedback_outliers if safety else 0,
                "stale_replies": safety.stale_replies if safety else 0,
            },
            "engage_heartbeat": self._heartbeat_detail(),
            "limits": self.config.limits.fingerprint(),
            "limiter_lag": safety.limiter.lag_report() if safety else {},
            **_percentiles_us("arrival_to_write", list(self._arrival_to_write_ns)),
        }

    def _heartbeat_detail(self) -> dict[str, Any]:
        safety = self.safety
        detail: dict[str, Any] = {"supervisor": self.p.engage_heartbeat}
        if safety is not None and self.config.engage_heartbeat:
            last = safety.heartbeat_ns
            detail["engaged"] = safety.heartbeat_engaged if last is not None else None
            detail["age_ms"] = (self._now_ns - last) / 1e6 if last is not None else None
        return detail


def _instance_of(key: str) -> str:
    """The instance a command key names (``.../cueing/<instance>/command``)."""
    start = key.find(_INSTANCE_IN_KEY)
    return key[start + len(_INSTANCE_IN_KEY) :].split("/", 1)[0] if start >= 0 else ""


def _percentiles_us(name: str, values_ns: list[int]) -> dict[str, float]:
    if not values_ns:
        return {}
    return {f"{name}_p50_us": percentile(values_ns, 50) / 1e3, f"{name}_p99_us": percentile(values_ns, 99) / 1e3,
            f"{name}_max_us": max(values_ns) / 1e3, f"{name}_samples": float(len(values_ns))}  # fmt: skip
