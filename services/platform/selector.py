"""SourceSelector: which cueing instance the seat follows, and the command it follows now.

Pure: no bus, no clock, no port. The service hands it every command with the instance its key
names, the instances' liveliness, the newest physics frame and the time (``now_ns``, the
platform's monotonic clock) as values; it answers with the command to hand to the safety
controller at this write slot, and with events (a switch, a lost instance) to publish.

What it decides:

* **Use** (``use``): a switch crossfades over ``crossfade_s`` worth of frames from the outgoing
  instance's command for the same frame to the incoming one's (both live), or from the pose last
  followed (frozen) when the outgoing one is dead or a crossfade is still running, so no switch
  steps. The weight goes by frames, not by the wall clock, so a command that waits for its slot
  or comes late does not advance the fade (and replay blends exactly as the run did); it follows
  a smoothstep, so the fade adds no rate at its ends: the first frames after a switch move as
  the outgoing stream moves, however far apart the two streams sit. An outgoing stream that has
  not yet sent the frame is carried on from its last two frames (a stream one frame late would
  otherwise be held, then catch up by two frames in one).
  Every switch raises the control term (fencing: the term is in every platform state).
* **Failover**: if the followed instance's liveliness vanishes, or it misses
  ``failover_missed_frames`` physics frames that the standby has answered (late delivery of both
  is no reason to switch), the selector switches to ``standby`` if that instance may be
  followed (live, publishing, heard within ``SILENT_NS``), else reports the instance lost (the
  safety controller's watchdog then parks the seat).
* **Refusal**: an instance that is not live, has never published, or has been silent for
  ``SILENT_NS`` is never switched to, by the operator or by a failover.
* **Fencing**: an instance that comes back never takes control by itself: only ``use`` or a
  failover change who is followed.
* **Order**: per instance, frames must rise (else ``commands_out_of_order``); one far ahead is
  junk (``commands_frame_jump``); a source silent for ``SOURCE_RESTART_NS`` whose frames start
  over is a new stream, taken only while the seat is not following. The followed instance's
  frames go out in frame order, one per write slot; a backlog over ``MAX_BACKLOG`` is superseded
  by the newest; a frame whose source stamp is older than ``command_max_age_s`` when its slot
  comes is skipped (``frames_stale``: the gate would refuse it).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from drivesim.common.bus import Counters
from drivesim.common.topics import FRAME_RATE_HZ
from drivesim.services.platform.envelope import PoseCommand
from drivesim.services.platform.kinematics import SeatPose

# A frame id this far ahead of what was seen is junk (a flood, a broken sender), not a frame: one
# such message would otherwise make every later real frame look old (10 s of frames at 90 Hz).
MAX_FRAME_JUMP = 900
# A source silent this long whose frames then start over (lower ids, or far ahead) is a new
# stream: physics or a telemetry source restarted, or replaced. Taken only while the seat is not
# following (the silence has parked it), so arming follows the new stream; while following, the
# old rule stands and such frames are dropped.
SOURCE_RESTART_NS = 500_000_000
# An instance not heard for this long may not be switched to (by ``use`` or a failover).
SILENT_NS = 500_000_000
MAX_SOURCES = 16  # cueing instances tracked at once: a flood of made-up names must not grow the table
# Unwritten frames of the followed instance before the newest jumps the queue. With two write
# slots per frame period a backlog drains by itself (one extra frame a period: a burst of four
# after a stall is caught up within four frames); a longer one would be latency, so the newest
# goes out (counted as frames_superseded).
MAX_BACKLOG = 4
HISTORY_FRAMES = 8  # commands kept per cueing instance (for catching up and frame-paired blends)
# An outgoing stream behind the frame being blended is carried on at its last rate for at most
# this many frames, then held: a stream that late has stalled, and guessing further is guessing.
MAX_CARRY_FRAMES = 3


@dataclass(frozen=True, slots=True)
class SelectorEvent:
    """A change of who is followed (``cueing_switch``) or the loss of the followed instance with
    no standby to take over (``cueing_lost``); ``detail`` says why."""

    reason: str
    detail: str
    instance: str
    term: int


@dataclass(slots=True)
class _Kept:
    frame: int
    pose: SeatPose
    source_stamp_ns: int  # the sender's stamp, on the platform's monotonic clock
    received_ns: int  # arrival in the platform (monotonic)


@dataclass
class Source:
    """What the selector knows of one cueing instance."""

    pose: SeatPose | None = None
    frame: int = -1
    received_ns: int = 0
    alive: bool = True
    history: deque[_Kept] = field(default_factory=lambda: deque(maxlen=HISTORY_FRAMES))

    def pose_at(self, frame: int) -> SeatPose | None:
        """Its command for ``frame`` if still kept; for a frame it has not sent yet, its newest
        carried on at the rate of its last two frames (for at most ``MAX_CARRY_FRAMES``); else
        its newest."""
        for kept in reversed(self.history):
            if kept.frame == frame:
                return kept.pose
        if self.pose is None or frame < self.frame or len(self.history) < 2:
            return self.pose
        last, before = self.history[-1], self.history[-2]
        ahead = min(frame - last.frame, MAX_CARRY_FRAMES) / (last.frame - before.frame)
        return SeatPose(*(b + ahead * (b - a) for a, b in zip(before.pose, last.pose, strict=True)))


class SourceSelector:
    """Source selection, crossfade, failover and fencing for the platform (see the module doc)."""

    def __init__(
        self,
        active: str,
        *,
        standby: str = "",
        crossfade_s: float = 1.0,
        frame_rate_hz: float = FRAME_RATE_HZ,
        failover_missed_frames: int = 5,
        command_max_age_s: float = 0.05,
        counters: Counters | None = None,
    ) -> None:
        self.active = active
        self.standby = standby
        self.crossfade_s = crossfade_s
        self.frame_rate_hz = frame_rate_hz
        self.failover_missed_frames = failover_missed_frames
        self.max_age_ns = round(command_max_age_s * 1e9)
        self.counters = counters if counters is not None else Counters()
        self.sources: dict[str, Source] = {}
        self.term = 0
        self.fade_from: str | None = None  # live crossfade from this instance's commands
        self._fade_pose: SeatPose | None = None  # or from this frozen pose (dead outgoing, re-switch)
        self._fade_start_frame: int | None = None  # the last frame before the fade (None: not yet known)
        self._weight = 1.0  # the incoming instance's weight in the pose last handed out
        self.last_followed_frame = -1  # the newest frame of the followed instance handed out
        self.latest_physics_frame = -1
        self._stale_counted = -1
        self._lag_reported: str | None = None  # the instance whose lag was reported (once)
        self._lag_reported_frame = -1  # its newest frame when it was reported
        self._last_pose: SeatPose | None = None  # the pose last handed out
        self._events: list[SelectorEvent] = []

    # -- inputs ------------------------------------------------------------------------------

    def receive(
        self,
        instance: str,
        frame: int,
        pose: SeatPose,
        *,
        source_stamp_ns: int,
        received_ns: int,
        following: bool,
    ) -> bool:
        """A command that came on ``instance``'s key. ``following``: the seat follows commands
        now (soft start or active). False if it was dropped (counted)."""
        src = self._source(instance)
        if src is None:
            return False
        restarted = frame <= src.frame or (src.frame >= 0 and frame - src.frame > MAX_FRAME_JUMP)
        if restarted and src.frame >= 0 and received_ns - src.received_ns >= SOURCE_RESTART_NS and not following:
            self.counters.add("source_restarts")
            src.frame = -1
            src.history.clear()
            if instance == self.active:
                self.last_followed_frame = -1
                self.latest_physics_frame = frame
        elif frame <= src.frame:
            self.counters.add("commands_out_of_order")
            return False
        elif src.frame >= 0 and frame - src.frame > MAX_FRAME_JUMP:
            self.counters.add("commands_frame_jump")
            return False
        elif src.frame < 0 and self.latest_physics_frame >= 0 and frame - self.latest_physics_frame > MAX_FRAME_JUMP:
            # A new stream's first frame far ahead of physics is junk too (a flood names made-up
            # instances), and taken it would make every followed frame look thousands late.
            self.counters.add("commands_frame_jump")
            return False
        src.pose = pose
        src.frame, src.received_ns, src.alive = frame, received_ns, True
        src.history.append(_Kept(frame, pose, source_stamp_ns, received_ns))
        if instance in (self.active, self.standby):
            # Only who may be followed says how far physics has got: any other name on a
            # cueing key (a made-up one, a stray tool) must not make the followed one look late.
            self.latest_physics_frame = max(self.latest_physics_frame, frame)
        return True

    def physics_frame(self, frame: int) -> None:
        """The newest vehicle state's frame (for failover on missed frames)."""
        # Judged against the commands' frames (cueing answers physics frames): one spoofed or
        # broken state far ahead must not make the followed instance look thousands of frames late.
        newest = max((s.frame for s in self.sources.values()), default=-1)
        if newest >= 0 and frame - newest > MAX_FRAME_JUMP:
            self.counters.add("vehicle_frame_jump")
            return
        self.latest_physics_frame = max(self.latest_physics_frame, frame)

    def liveness(self, instance: str, alive: bool, now_ns: int) -> None:
        """An instance's liveliness token appeared or vanished."""
        src = self.sources.get(instance)
        if src is None:
            if not alive:
                return
            src = self._source(instance)
            if src is None:
                return
        src.alive = alive
        if not alive and instance == self.active:
            self._failover(now_ns, f"cueing/{instance} vanished")

    def refusal(self, instance: str, now_ns: int) -> str | None:
        """Why ``instance`` may not be followed now (None: it may)."""
        src = self.sources.get(instance)
        if src is None or src.pose is None or not src.alive:
            return f"cueing/{instance} is not publishing; start it before switching to it"
        if now_ns - src.received_ns > SILENT_NS:
            return f"cueing/{instance} has been silent for {(now_ns - src.received_ns) / 1e9:.1f} s"
        return None

    def use(self, instance: str, now_ns: int, reason: str, *, failover: bool = False) -> None:
        """Follow ``instance`` from now (the caller checked :meth:`refusal` where it matters)."""
        fading = self.crossfade() < 1.0
        if instance == self.active and not fading:
            return
        outgoing = self.sources.get(self.active)
        if not failover and not fading and outgoing is not None and outgoing.alive and outgoing.pose is not None:
            self.fade_from, self._fade_pose = self.active, None  # blend the two live streams
        else:
            self.fade_from, self._fade_pose = None, self._last_pose  # from where the seat is heading
        # The fade counts from the last frame handed out (if none yet, from the first to come).
        self._fade_start_frame = self.last_followed_frame if self.last_followed_frame >= 0 else None
        self._weight = 0.0 if self.fade_frames() > 0 else 1.0
        self.active = instance
        self.term += 1
        self.counters.add("switches")
        self._events.append(
            SelectorEvent("cueing_switch", f"{reason}; now cueing/{instance}, term {self.term}", instance, self.term)
        )

    def check_failover(self, now_ns: int, *, following: bool) -> None:
        """Fail over if the followed instance misses frames the standby answers."""
        src = self.sources.get(self.active)
        if src is None or src.frame < 0 or not following:
            return  # a still seat misses nothing (at start the first states come before commands)
        missed = self.latest_physics_frame - src.frame
        if missed < self.failover_missed_frames:
            if self._lag_reported == self.active and src.frame > self._lag_reported_frame:
                self._lag_reported = None  # it spoke again and caught up: a new lag is reported again
            return
        if self._lag_reported == self.active:
            return
        cand = self.sources.get(self.standby)
        live_standby = cand is not None and cand.alive and self.standby != self.active
        if live_standby and cand is not None and cand.frame - src.frame < self.failover_missed_frames:
            # Only leave for a standby that answers the frames this one misses. Behind the newest
            # vehicle state by itself is no proof: the commands take one hop more than the state,
            # and on a busy host they arrive late together, the standby's as well.
            return
        self._failover(now_ns, f"cueing/{self.active} missed {missed} frames")

    # -- output ------------------------------------------------------------------------------

    def next_command(self, now_ns: int, *, following: bool, slot_due: bool) -> PoseCommand | None:
        """The oldest frame of the followed instance the seat has not had yet (blended during a
        crossfade), or None. While following, only at a write slot (``slot_due``)."""
        src = self.sources.get(self.active)
        if src is None or src.frame <= self.last_followed_frame:
            return None
        if following and not slot_due:
            return None  # it waits for the next write slot
        waiting = []
        for kept in src.history:
            if kept.frame <= self.last_followed_frame:
                continue
            if now_ns - kept.source_stamp_ns > self.max_age_ns:
                if kept.frame > self._stale_counted:
                    self._stale_counted = kept.frame
                    self.counters.add("frames_stale")
                continue
            waiting.append(kept)
        if not waiting:
            return None
        # Frame by frame while the seat keeps up (a jittery arrival waits a few ms for its slot);
        # with more than MAX_BACKLOG waiting — a stream faster than the seat is written, or a
        # stall — the newest goes out, so the lag never builds up.
        kept = waiting[-1] if len(waiting) > MAX_BACKLOG else waiting[0]
        if len(waiting) > MAX_BACKLOG:
            self.counters.add("frames_superseded", len(waiting) - 1)
        self.last_followed_frame = kept.frame
        pose = self._blend(kept.frame, kept.pose)
        return PoseCommand(kept.frame, kept.source_stamp_ns, kept.received_ns, pose[0], pose[1], pose[2])

    def crossfade(self) -> float:
        """The incoming instance's weight in the pose last handed out, 0..1 (1: no crossfade running)."""
        return self._weight

    def fade_frames(self) -> int:
        """Frames a crossfade lasts (0: switches do not fade)."""
        return max(0, round(self.crossfade_s * self.frame_rate_hz))

    def take_events(self) -> list[SelectorEvent]:
        events, self._events = self._events, []
        return events

    # -- internals ---------------------------------------------------------------------------

    def _source(self, name: str) -> Source | None:
        """The table's entry for ``name``, made if there is room (None: the table is full)."""
        src = self.sources.get(name)
        if src is not None:
            return src
        if len(self.sources) >= MAX_SOURCES and not self._evict():
            self.counters.add("commands_source_table_full")
            return None
        src = self.sources[name] = Source()
        return src

    def _evict(self) -> bool:
        """Make room by forgetting the longest-silent instance that is neither followed nor standby."""
        keep = {self.active, self.standby, self.fade_from}
        candidates = [(s.received_ns, n) for n, s in self.sources.items() if n not in keep]
        if not candidates:
            return False
        del self.sources[min(candidates)[1]]
        return True

    def _blend(self, frame: int, pose: SeatPose) -> SeatPose:
        if self.fade_from is not None or self._fade_pose is not None:
            if self._fade_start_frame is None:
                self._fade_start_frame = frame - 1
            n = self.fade_frames()
            progress = 1.0 if n <= 0 else min(1.0, (frame - self._fade_start_frame) / n)
            self._weight = progress * progress * (3.0 - 2.0 * progress)  # smoothstep: no rate at either end
        else:
            self._weight = 1.0
        w = self._weight
        start = self._fade_pose
        if self.fade_from is not None:
            old = self.sources.get(self.fade_from)
            start = old.pose_at(frame) if old is not None else None
        if w >= 1.0:
            self.fade_from = self._fade_pose = None
        elif start is not None:
            pose = SeatPose(*(a + w * (b - a) for a, b in zip(start, pose, strict=True)))
        self._last_pose = pose
        return pose

    def _failover(self, now_ns: int, why: str) -> None:
        standby = self.standby
        self.counters.add("failovers")
        if standby and standby != self.active and self.refusal(standby, now_ns) is None:
            self.use(standby, now_ns, f"failover: {why}", failover=True)
            return
        self._events.append(SelectorEvent("cueing_lost", why, self.active, self.term))
        # Report this loss once, not at every step (nor again as missed frames after a vanished
        # token), until the instance speaks again and catches up; the watchdog parks. Should the
        # instance speak again, it is still the one followed.
        self._lag_reported = self.active
        lost = self.sources.get(self.active)
        self._lag_reported_frame = lost.frame if lost is not None else -1
