"""The protocol engine: a pure state machine over a protocol's steps.

It is driven by time (``now_ns``), physics events (lap, crash), the vehicle state, and operator
operations (answers, FMS ratings, continue, crash, abort). It never does I/O: what it decides
comes out as **records** (plain dicts to append to the session log, in order) and **commands**
to other services (physics, platform, recorder). Its whole state can be rebuilt from the records
it wrote (:meth:`Engine.begin` with a log), which is how a killed session resumes: answers
already given are kept, a questionnaire goes on at the next item, a lap in progress starts again.

Rules (also in docs/experiment.md):
- each drive step starts with the car reset to the protocol's start (line, lane) and released;
- a lap ends by a lap event, a crash (physics or marked by the operator), the lap time limit, or
  the exposure limit; the SSQ that follows it is taken at once, with the car held;
- after a crash's SSQ, ``on_crash`` decides: next lap, repeat the lap, or stop (post-exposure);
- the exposure clock runs in steps marked exposed and stops for good at post-exposure;
- a familiarisation or break interrupted by a restart runs again in full;
- the vehicle states of a lap (while released, up to the frame that ended it) are kept and its
  driving-performance measures (measures.py) go into its ``trial_end`` record;
- answers given by a simulation (``synthetic``) are marked so in the session, answer and ssq
  records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from drivesim.common.messages import PhysicsEvent, PhysicsEventKind, VehicleState
from drivesim.services.experiment import ssq
from drivesim.services.experiment.measures import LaneGeometry, LapTrace
from drivesim.services.experiment.protocol import Protocol, Step

CAR_RETRY_S = 1.0  # re-assert the car's hold/release when physics disagrees for this long


class Refused(Exception):
    """An operator operation that does not apply now, with the reason to show."""


@dataclass(frozen=True)
class Command:
    target: str  # physics | platform | recorder
    op: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Trial:
    """How the lap before the current questionnaire ended, and where to go after it."""

    ended_by: str = ""
    lap_time: float | None = None
    goto: int | None = None


class Engine:
    def __init__(
        self,
        protocol: Protocol,
        session: str,
        participant: str,
        participant_info: dict[str, Any] | None = None,
        lane: LaneGeometry | None = None,
        steering_ratio: float = 0.0,
        synthetic: bool = False,
    ) -> None:
        self.protocol = protocol
        self.session = session
        self.participant = participant
        self.participant_info = dict(participant_info or {})  # age, sex, driving experience (optional)
        self.lane = lane  # the lane driven in; None: no driving measures
        self.steering_ratio = steering_ratio
        self.synthetic = synthetic  # the answers come from a simulation, not from a person
        self.trace: LapTrace | None = None
        self.index = -1  # current step; -1 before begin
        self.status = "idle"  # idle | running | finished | aborted
        self.answers: dict[int, int] = {}  # item -> rating, for the open questionnaire
        self.completed: list[dict[str, Any]] = []  # ssq records, in order
        self.lap_times: dict[int, float] = {}
        self.crashes = 0
        self.fms_last = -1
        self.fms_due = False
        self.warnings = 0
        self.trial = _Trial()
        self.car = ""  # what the car was last told: hold | drive | park
        self.platform = ""
        self._records: list[dict[str, Any]] = []
        self._commands: list[Command] = []
        self._step_start_ns = 0
        self._exposure_base_s = 0.0
        self._exposure_since_ns: int | None = None
        self._session_base_s = 0.0
        self._begin_ns = 0
        self._next_fms_ns: int | None = None
        self._car_cmd_ns = 0
        self._trial_open = False  # a drive step whose lap has not ended yet

    # ------------------------------------------------------------ outputs

    def take_records(self) -> list[dict[str, Any]]:
        out, self._records = self._records, []
        return out

    def take_commands(self) -> list[Command]:
        out, self._commands = self._commands, []
        return out

    @property
    def current(self) -> Step | None:
        return self.protocol.steps[self.index] if 0 <= self.index < len(self.protocol.steps) else None

    @property
    def administration(self) -> int:
        return len(self.completed) + 1

    @property
    def running(self) -> bool:
        return self.status == "running"

    def exposure_s(self, now_ns: int) -> float:
        running = 0.0 if self._exposure_since_ns is None else (now_ns - self._exposure_since_ns) / 1e9
        return self._exposure_base_s + running

    def session_s(self, now_ns: int) -> float:
        return self._session_base_s + (now_ns - self._begin_ns) / 1e9

    def next_item(self) -> int:
        """The lowest SSQ item not answered yet in the open questionnaire, 0 if none is open."""
        step = self.current
        if not self.running or step is None or not step.is_questionnaire:
            return 0
        return next((i for i in range(1, ssq.N_ITEMS + 1) if i not in self.answers), 0)

    def _record(self, now_ns: int, rtype: str, **fields: Any) -> dict[str, Any]:
        rec = {
            "type": rtype,
            "step": self.index,
            "exposure_s": round(self.exposure_s(now_ns), 3),
            "session_s": round(self.session_s(now_ns), 3),
            **fields,
        }
        self._records.append(rec)
        return rec

    # ------------------------------------------------------------ start and resume

    def begin(self, now_ns: int, log: list[dict[str, Any]] | None = None) -> None:
        """Start the session, or resume it from the records of an earlier run."""
        self._begin_ns = now_ns
        self.status = "running"
        if not log:
            self._start_recorder()
            self._record(
                now_ns,
                "session",
                session=self.session,
                participant=self.participant,
                protocol=self.protocol.summary(),
                key_version=ssq.KEY_VERSION,
                participant_info=self.participant_info,
                synthetic=self.synthetic,
            )
            self._enter(0, now_ns)
            return
        resume_at = self._restore(log)
        if self.status != "running":
            return  # that session had ended; nothing to resume
        self._start_recorder()
        self._record(now_ns, "resume", at=resume_at)
        self._enter(resume_at, now_ns, resumed=True)

    def _start_recorder(self) -> None:
        self._commands.append(
            Command("recorder", "start", {"session_id": self.session, "participant_id": self.participant})
        )

    def _restore(self, log: list[dict[str, Any]]) -> int:
        at = 0
        for rec in log:
            kind = rec.get("type")
            self._exposure_base_s = float(rec.get("exposure_s", self._exposure_base_s))
            self._session_base_s = float(rec.get("session_s", self._session_base_s))
            if kind == "session":
                self.synthetic = bool(rec.get("synthetic", False))
                self.participant_info = dict(rec.get("participant_info") or {})
            elif kind == "phase":
                at = int(rec["step"])
                step = self.protocol.steps[at]
                if step.kind == "drive":
                    self.trial = _Trial()
            elif kind == "lap":
                self.lap_times[int(rec["trial"])] = float(rec["lap_time"])
            elif kind == "crash":
                self.crashes += 1
            elif kind == "trial_end":
                goto = rec.get("goto")
                self.trial = _Trial(rec["ended_by"], rec.get("lap_time"), None if goto is None else int(goto))
            elif kind == "answer" and int(rec["administration"]) == self.administration:
                self.answers[int(rec["item"])] = int(rec["value"])
            elif kind == "ssq":
                self.completed.append(rec)
                self.answers = {}
            elif kind == "fms":
                self.fms_last = int(rec["value"])
            elif kind == "end":
                self.status = str(rec["status"])
        self.index = at
        return at

    # ------------------------------------------------------------ steps

    def _enter(self, index: int, now_ns: int, resumed: bool = False) -> None:
        if index >= len(self.protocol.steps):
            self._finish(now_ns, "finished", "protocol complete")
            return
        self.index = index
        step = self.protocol.steps[index]
        self._step_start_ns = now_ns
        if not resumed:
            self.answers = {}
        self.fms_due = False
        self._next_fms_ns = now_ns + int(step.fms_interval_s * 1e9) if step.fms_interval_s > 0 else None
        self._record(now_ns, "phase", name=step.name, kind=step.kind, trial=step.trial, resumed=resumed)
        # The exposure clock: runs in exposed steps, stops for good once the participant is out.
        if step.exposed and step.kind != "post_exposure":
            if self._exposure_since_ns is None:
                self._exposure_since_ns = now_ns
        elif self._exposure_since_ns is not None:
            self._exposure_base_s = self.exposure_s(now_ns)
            self._exposure_since_ns = None
        self._set_platform(step.platform)
        if step.kind == "drive":
            self.trial = _Trial()
            self._trial_open = True
            self.trace = LapTrace(self.lane, self.steering_ratio) if self.lane is not None else None
            start = {"distance": self.protocol.start_distance, "lane": self.protocol.start_lane}
            self._commands.append(Command("physics", "reset", start))
            self._commands.append(Command("recorder", "split"))
            self._set_car("drive", now_ns, force=True)
        else:
            self._trial_open = False
            self._set_car(step.car, now_ns, force=resumed)

    def _set_car(self, mode: str, now_ns: int, force: bool = False) -> None:
        if mode != self.car or force:
            self._commands.append(Command("physics", "release" if mode == "drive" else "hold"))
            self._car_cmd_ns = now_ns
        self.car = mode

    def _set_platform(self, mode: str) -> None:
        if mode == self.platform:
            return
        # 'hold' and 'drive' are both armed (a held car sends the neutral pose); 'park' disarms.
        armed_before = self.platform in ("hold", "drive")
        if mode == "park":
            self._commands.append(Command("platform", "disarm"))
        elif not armed_before:
            self._commands.append(Command("platform", "arm"))
        self.platform = mode

    def _end_trial(self, now_ns: int, ended_by: str, lap_time: float | None = None) -> None:
        step = self.current
        assert step is not None and step.kind == "drive"
        self._trial_open = False
        post = self.protocol.post_exposure_index()
        after_ssq = step.index + 2
        if ended_by == "crash":
            rule = self.protocol.on_crash
            goto = {"next": after_ssq, "repeat": step.index, "stop": post}[rule]
        elif ended_by == "exposure":
            goto = post
        else:
            goto = after_ssq
        if goto is None:  # no post-exposure phase: stopping means finishing
            goto = len(self.protocol.steps)
        self.trial = _Trial(ended_by, lap_time, goto)
        extra: dict[str, Any] = {}
        if self.trace is not None:
            extra["measures"] = self.trace.measures()
            self.trace = None
        self._record(now_ns, "trial_end", trial=step.trial, ended_by=ended_by, lap_time=lap_time, goto=goto, **extra)
        self._enter(step.index + 1, now_ns)

    def _finish(self, now_ns: int, status: str, reason: str, estop: bool = False) -> None:
        if self._exposure_since_ns is not None:
            self._exposure_base_s = self.exposure_s(now_ns)
            self._exposure_since_ns = None
        self.status = status
        self.fms_due = False
        self._trial_open = False
        self._commands.append(Command("physics", "hold"))
        self.car = "park"
        if estop:
            self._commands.append(Command("platform", "estop"))
        elif self.platform != "park":
            self._commands.append(Command("platform", "disarm"))
        self.platform = "park"
        self._commands.append(Command("recorder", "stop"))
        self._record(now_ns, "end", status=status, reason=reason)

    # ------------------------------------------------------------ time and physics

    def next_deadline_ns(self) -> int | None:
        step = self.current
        if not self.running or step is None:
            return None
        deadlines = []
        if step.duration_s > 0:
            deadlines.append(self._step_start_ns + int(step.duration_s * 1e9))
        if step.kind == "drive" and self.protocol.max_lap_s > 0:
            deadlines.append(self._step_start_ns + int(self.protocol.max_lap_s * 1e9))
        if self._next_fms_ns is not None and not self.fms_due:
            deadlines.append(self._next_fms_ns)
        return min(deadlines) if deadlines else None

    def step(
        self,
        now_ns: int,
        events: list[PhysicsEvent],
        vehicle: VehicleState | None = None,
        states: list[VehicleState] | None = None,
    ) -> None:
        """``states``: every vehicle state since the last step, in order (for the lap's measures)."""
        step = self.current
        if not self.running or step is None:
            return
        if step.kind == "drive" and self._trial_open:
            self._trace(states or [], events)
            for ev in events:
                if ev.kind is PhysicsEventKind.LAP:
                    self._record(
                        now_ns, "lap", trial=step.trial, lap_time=ev.lap_time, full_lap=ev.detail.get("full_lap", True)
                    )
                    self.lap_times[step.trial] = ev.lap_time
                    self._end_trial(now_ns, "lap", ev.lap_time)
                    return
                if ev.kind is PhysicsEventKind.CRASH:
                    self._crash(now_ns, "physics", str(ev.detail.get("reason", "")))
                    return
            elapsed = (now_ns - self._step_start_ns) / 1e9
            if self.protocol.max_lap_s > 0 and elapsed >= self.protocol.max_lap_s:
                self._end_trial(now_ns, "time")
                return
            if self.protocol.max_exposure_s > 0 and self.exposure_s(now_ns) >= self.protocol.max_exposure_s:
                self._end_trial(now_ns, "exposure")
                return
            if self._next_fms_ns is not None and now_ns >= self._next_fms_ns:
                self.fms_due = True
        elif step.duration_s > 0 and now_ns - self._step_start_ns >= step.duration_s * 1e9:
            self._enter(step.index + 1, now_ns)
            return
        self._reconcile_car(now_ns, vehicle)

    def _trace(self, states: list[VehicleState], events: list[PhysicsEvent]) -> None:
        """Keep the lap's states: released, not crashed, up to the frame of a lap or crash event."""
        if self.trace is None:
            return
        ends = [ev.frame for ev in events if ev.kind in (PhysicsEventKind.LAP, PhysicsEventKind.CRASH)]
        last_frame = min(ends) if ends else None
        for st in states:
            if last_frame is not None and st.frame > last_frame:
                break
            if not st.held and not st.crashed:
                self.trace.add(st.sim_time, st.lateral_offset, st.speed, st.steer_angle)

    def _reconcile_car(self, now_ns: int, vehicle: VehicleState | None) -> None:
        """Physics may hold or release the car by itself (its input guard); say it again."""
        if vehicle is None or now_ns - self._car_cmd_ns < CAR_RETRY_S * 1e9:
            return
        want_held = self.car != "drive"
        if vehicle.held != want_held and not vehicle.crashed:
            self._commands.append(Command("physics", "hold" if want_held else "release"))
            self._car_cmd_ns = now_ns

    def _crash(self, now_ns: int, source: str, cause: str) -> None:
        step = self.current
        assert step is not None
        self.crashes += 1
        self._record(now_ns, "crash", trial=step.trial, source=source, cause=cause)
        self._end_trial(now_ns, "crash")

    def command_failed(self) -> None:
        self.warnings += 1

    # ------------------------------------------------------------ operator operations

    def answer(self, now_ns: int, administration: int, item: int, value: int) -> dict[str, Any] | None:
        """Record one SSQ answer; returns the completed SSQ record when it was the last item."""
        step = self.current
        if not self.running or step is None or not step.is_questionnaire:
            raise Refused("no questionnaire is open")
        if administration != self.administration:
            raise Refused(f"the open questionnaire is number {self.administration}, not {administration}")
        if isinstance(item, bool) or not isinstance(item, int) or not 1 <= item <= ssq.N_ITEMS:
            raise Refused(f"item must be 1..{ssq.N_ITEMS}, not {item!r}")
        if item in self.answers:
            raise Refused(f"item {item} is already answered ({self.answers[item]})")
        try:
            rating = ssq.check_rating(value)
        except ValueError as exc:
            raise Refused(str(exc)) from None
        self.answers[item] = rating
        marks = {"synthetic": True} if self.synthetic else {}
        self._record(now_ns, "answer", administration=administration, item=item, value=rating, **marks)
        if len(self.answers) < ssq.N_ITEMS:
            return None
        return self._complete(now_ns, step)

    def _complete(self, now_ns: int, step: Step) -> dict[str, Any]:
        answers = [self.answers[i] for i in range(1, ssq.N_ITEMS + 1)]
        scores = ssq.score(answers)
        follows = step.trial if step.kind == "questionnaire" else 0
        rec = self._record(
            now_ns,
            "ssq",
            session=self.session,
            participant=self.participant,
            protocol=self.protocol.name,
            administration=self.administration,
            label=step.label,
            trial=follows,
            ended_by=self.trial.ended_by if follows else "",
            after_crash=bool(follows) and self.trial.ended_by == "crash",
            location=step.location,
            lap_time=self.trial.lap_time if follows else None,
            key_version=ssq.KEY_VERSION,
            answers=answers,
            raw_nausea=scores.raw_nausea,
            raw_oculomotor=scores.raw_oculomotor,
            raw_disorientation=scores.raw_disorientation,
            nausea=scores.nausea,
            oculomotor=scores.oculomotor,
            disorientation=scores.disorientation,
            total=scores.total,
            synthetic=self.synthetic,
        )
        self.completed.append(rec)
        goto = self.trial.goto if follows and self.trial.goto is not None else step.index + 1
        self._enter(goto, now_ns)
        return rec

    def fms(self, now_ns: int, value: int) -> None:
        step = self.current
        if not self.running or step is None or step.kind != "drive" or not self._trial_open:
            raise Refused("FMS ratings are taken while driving")
        try:
            rating = ssq.check_fms(value)
        except ValueError as exc:
            raise Refused(str(exc)) from None
        self.fms_last = rating
        self.fms_due = False
        if step.fms_interval_s > 0:
            self._next_fms_ns = now_ns + int(step.fms_interval_s * 1e9)
        self._record(now_ns, "fms", trial=step.trial, value=rating)

    def cont(self, now_ns: int) -> None:
        """The operator ends a familiarisation or a break now."""
        step = self.current
        if not self.running or step is None or step.kind not in ("familiarise", "break"):
            raise Refused("only a familiarisation or a break can be ended early")
        self._record(now_ns, "continue", name=step.name)
        self._enter(step.index + 1, now_ns)

    def mark_crash(self, now_ns: int) -> None:
        step = self.current
        if not self.running or step is None or step.kind != "drive" or not self._trial_open:
            raise Refused("a crash can be marked only while a lap is being driven")
        self._crash(now_ns, "operator", "marked by the operator")

    def abort(self, now_ns: int, reason: str, estop: bool = False) -> None:
        if not self.running:
            raise Refused(f"the session is {self.status}")
        self._finish(now_ns, "aborted", reason or "aborted by the operator", estop=estop)

    # ------------------------------------------------------------ state

    def state(self, now_ns: int) -> dict[str, Any]:
        step = self.current
        finished = self.status in ("finished", "aborted")
        if finished:
            kind = self.status
        elif step is None:
            kind = "idle"
        else:
            kind = step.kind
        waiting = ""
        if self.running and step is not None:
            if step.is_questionnaire:
                waiting = "ssq"
            elif step.kind == "break" and step.duration_s == 0:
                waiting = "continue"
        last_trial = max([s.trial for s in self.protocol.steps[: self.index + 1] if s.trial] or [0])
        return {
            "session": self.session,
            "participant": self.participant,
            "protocol": self.protocol.name,
            "phase": self.status if finished or step is None else step.name,
            "kind": kind,
            "step": max(self.index, 0),
            "steps": len(self.protocol.steps),
            "trial": last_trial,
            "trials": self.protocol.trials,
            "phase_elapsed_s": 0.0 if finished else max(0.0, (now_ns - self._step_start_ns) / 1e9),
            "phase_duration_s": step.duration_s if step is not None and not finished else 0.0,
            "exposure_s": self.exposure_s(now_ns),
            "car": self.car,
            "platform": self.platform,
            "waiting_for": waiting,
            "administration": self.administration,
            "ssq_item": self.next_item(),
            "fms_due": self.fms_due,
            "fms": self.fms_last,
            "crashes": self.crashes,
            "lap_times": [self.lap_times[t] for t in sorted(self.lap_times)],
            "warnings": self.warnings,
        }
