"""A simulated cohort: the whole study protocol for N scripted drivers, as fast as the machine runs.

    drivesim experiment simulate --participants 6 --seed S [--out DIR] [--protocol NAME|FILE]
                                 [--laps N] [--familiarise-s S] [--max-lap-s S] [--ssq-item-s S]

Each simulated participant is the services' real cores on a :class:`ManualClock`, stepped in
lockstep without Zenoh (as tests/replay does): the scripted driver (``input``, a driving style of
its own: cruise speed, steering noise, reaction lag, lateral-acceleration comfort), ``physics``
(lockstep), ``cueing`` (its commands are recorded; there is no seat), and the ``experiment``
service, whose session goes to the same results files as a real one. Its calls are carried out
directly: physics ``reset``/``hold``/``release`` on the physics core, the recorder's ``start``/
``split``/``stop`` on a recording written with the recorder's own writer (``RecordingFile``),
the platform's ``arm``/``disarm`` on nothing (a simulated rig has no seat). The cohort's
sessions advance frame by frame together.

The SSQ answers are **synthetic**, from a toy model (:class:`SyntheticAnswers`), not a model of
simulator sickness: they exist so a lab can dry-run its analysis. Every file says so: the
session, answer and ssq records (``synthetic: true``), ``session.json``, the ``synthetic``
column of ``ssq.csv``, the recordings' ``drivesim.session`` metadata and the report. The
participants' age, sex and driving experience are made up likewise.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivesim.common.bus import Received
from drivesim.common.clock import ManualClock
from drivesim.common.messages import Message, build_schema_hash, encode, wire_encoding
from drivesim.common.runtime import Call, CallResult, ControlError, Core, Inbox
from drivesim.common.topics import topic
from drivesim.common.version import VERSION
from drivesim.services.cueing.service import CueingParams, CueingService
from drivesim.services.experiment import ssq
from drivesim.services.experiment.protocol import Protocol, load_protocol
from drivesim.services.experiment.service import ExperimentParams, ExperimentService
from drivesim.services.input.service import InputParams, InputService
from drivesim.services.physics.service import PhysicsParams, PhysicsService
from drivesim.services.recorder.mcapfile import Channel, RecordingFile

RIG = "simulated"
NS_PER_S = 1_000_000_000
WALL_OFFSET_NS = 1_700_000_000_000_000_000  # the simulated wall clock: monotonic + this
SSQ_ITEM_S = 2.5  # an item read aloud and answered: 16 items ≈ 40 s, as the paper's totals suggest
CHUNK_BYTES = 4 * 1024 * 1024
# Items a VR driving simulator tends to raise first (general discomfort, fatigue, eyestrain,
# difficulty focusing, nausea, dizzy eyes open, fullness of head): the toy model rates these.
PRONE_ITEMS = (1, 2, 4, 5, 8, 12, 10)


# ----------------------------------------------------------------------------- who drives


@dataclass(frozen=True)
class Participant:
    code: str
    cruise_speed: float  # m/s
    steering_noise_deg: float
    reaction_lag_s: float
    max_lateral_accel: float  # m/s², how fast it takes the turns
    susceptibility: float  # 0 = never sick (toy SSQ model)
    seed: int
    info: dict[str, Any] = field(default_factory=dict)  # synthetic age, sex, driving experience


def cohort(n: int, seed: int) -> list[Participant]:
    """``n`` drivers with different styles, all from ``seed``."""
    rng = random.Random(seed)
    out = []
    for i in range(1, n + 1):
        age = max(18, round(rng.gauss(24.5, 2.14)))
        out.append(
            Participant(
                code=f"SIM{i:02d}",
                cruise_speed=round(rng.uniform(21.0, 29.0), 2),  # 25 m/s drives the paper's lap time
                steering_noise_deg=round(rng.uniform(0.3, 2.5), 2),
                reaction_lag_s=round(rng.uniform(0.0, 0.35), 3),
                max_lateral_accel=round(rng.uniform(3.0, 5.0), 2),
                # About half feel nothing (as 3 of the paper's 6 did), the others a little.
                susceptibility=0.0 if rng.random() < 0.5 else round(rng.uniform(0.2, 1.0), 2),
                seed=rng.randrange(1, 2**31),
                info={
                    "age": age,
                    "sex": rng.choices(["female", "male"], weights=[5, 1])[0],
                    "driving_experience_years": max(0, age - 18 - rng.randrange(0, 4)),
                },
            )
        )
    return out


class SyntheticAnswers:
    """A toy model of SSQ answers: each of a few items is rated slight (rarely moderate) with a
    probability that grows with the exposure and the participant's susceptibility; standing up
    afterwards adds a little. Deterministic for a seed."""

    def __init__(self, susceptibility: float, seed: int) -> None:
        self.susceptibility = susceptibility
        self._rng = random.Random(seed)

    def answers(self, exposure_s: float, standing: bool) -> list[int]:
        p = self.susceptibility * min(1.0, exposure_s / 1800.0) * (1.2 if standing else 1.0) * 0.5
        out = [0] * ssq.N_ITEMS
        for item in PRONE_ITEMS:
            if self._rng.random() < p:
                out[item - 1] = 2 if self._rng.random() < 0.15 else 1
        return out


# ----------------------------------------------------------------------------- the protocol


def shortened(
    protocol: Protocol, laps: int | None = None, familiarise_s: float | None = None, max_lap_s: float | None = None
) -> Protocol:
    """The protocol with fewer laps, a shorter familiarisation or a lap time limit (for a quick
    dry run or a test); its source says what was changed."""
    changes = []
    steps = list(protocol.steps)
    if laps is not None:
        steps = [s for s in steps if not s.trial or s.trial <= laps]
        changes.append(f"laps={laps}")
    if familiarise_s is not None:
        steps = [dataclasses.replace(s, duration_s=familiarise_s) if s.kind == "familiarise" else s for s in steps]
        changes.append(f"familiarise_s={familiarise_s:g}")
    if max_lap_s is not None:
        changes.append(f"max_lap_s={max_lap_s:g}")
    if not changes:
        return protocol
    return dataclasses.replace(
        protocol,
        source=f"{protocol.source} (shortened: {', '.join(changes)})",
        max_lap_s=protocol.max_lap_s if max_lap_s is None else max_lap_s,
        steps=tuple(dataclasses.replace(s, index=i) for i, s in enumerate(steps)),
    )


# ----------------------------------------------------------------------------- recordings


class Recorder:
    """The recorder's start/split/stop, written with its writer; one file per part."""

    def __init__(self, folder: Path, clock: ManualClock, params: dict[str, dict[str, Any]]) -> None:
        self.folder = folder
        self.clock = clock
        self.params = params
        self.file: RecordingFile | None = None
        self.part = 0
        self.session_id = self.participant_id = ""
        self.files: list[Path] = []
        self._channels: dict[str, Channel] = {}  # of the open file, by key

    def call(self, op: str, args: dict[str, Any]) -> None:
        if op == "start":
            self.stop("restarted")
            self.session_id = str(args.get("session_id", ""))
            self.participant_id = str(args.get("participant_id", ""))
            self.part = 0
            self._open()
        elif op == "split":
            if self.file is not None:
                self.stop("split")
                self.part += 1
                self._open()
        elif op == "stop":
            self.stop("stopped")

    def _open(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{self.session_id}_{self.participant_id}_{self.part:03d}.mcap"
        f = RecordingFile(path, CHUNK_BYTES, "zstd", opened_wall_ns=self.clock.wall_ns())
        f.add_metadata(
            "drivesim.session",
            {
                "rig": RIG,
                "session_id": self.session_id,
                "participant_id": self.participant_id,
                "software_version": VERSION,
                "schema_hash": build_schema_hash(),
                "started_wall_ns": str(self.clock.wall_ns()),
                "file_index": str(self.part),
                "previous_file": str(self.files[-1]) if self.files else "",
                "synthetic": "true",
                "simulated_by": "drivesim experiment simulate (scripted driver, synthetic SSQ answers)",
            },
        )
        f.add_metadata("drivesim.params", self.params)
        self.file = f
        self._channels = {}

    def write(self, key: str, msg: Message, log_ns: int) -> None:
        """Record ``msg`` on ``key``, logged at ``log_ns`` (the simulated wall clock now)."""
        file = self.file
        if file is None:
            return
        ch = self._channels.get(key)
        if ch is None:
            ch = file.channel(key, wire_encoding(type(msg)), topic(topic_name(key)), RIG)
            self._channels[key] = ch
        file.add(ch, log_ns, msg.stamp_ns, encode(msg))

    def stop(self, reason: str) -> None:
        if self.file is None:
            return
        f, self.file = self.file, None
        f.add_metadata("drivesim.recording_summary", {"reason": reason, "messages": str(f.messages)})
        self.files.append(f.close())


_TOPIC_OF_KEY: dict[str, str] = {}


def topic_name(key: str) -> str:
    return _TOPIC_OF_KEY[key]


# ----------------------------------------------------------------------------- one participant


class SimulatedSession:
    """One participant's stack in lockstep; :meth:`frame` advances it by one physics frame."""

    def __init__(
        self,
        who: Participant,
        protocol: Protocol,
        results_dir: Path,
        recordings_dir: Path,
        ssq_item_s: float = SSQ_ITEM_S,
        track: str = "",
    ) -> None:
        self.who = who
        self.clock = ManualClock(0, WALL_OFFSET_NS)
        self.ssq_item_s = ssq_item_s
        tables: dict[str, dict[str, Any]] = {
            "input/main": {
                "backend": "scripted",
                "script_lane": protocol.start_lane,
                "script_speeds": [who.cruise_speed],
                "script_steering_noise_deg": who.steering_noise_deg,
                "script_reaction_lag_s": who.reaction_lag_s,
                "script_max_lateral_accel": who.max_lateral_accel,
                "script_seed": who.seed,
            },
            "physics/main": {"lockstep": True, "track": track, "start_lane": protocol.start_lane},
            "cueing/study": {"algorithm": "study"},
            "experiment/main": {
                "results_dir": str(results_dir),
                "synthetic_answers": True,
                "track": track,
            },
        }
        self.input = InputService(InputParams.from_mapping(tables["input/main"], where="input"))
        self.physics = PhysicsService(PhysicsParams.from_mapping(tables["physics/main"], where="physics"))
        self.cueing = CueingService(CueingParams.from_mapping(tables["cueing/study"], where="cueing"), "study")
        self.experiment = ExperimentService(
            ExperimentParams.from_mapping(tables["experiment/main"], where="experiment")
        )
        self.cores: tuple[Core, ...] = (self.input, self.physics, self.cueing, self.experiment)
        for core in self.cores:
            core.clock = self.clock
        self.inbox = {id(c): Inbox() for c in self.cores}
        self.keys = {id(c): {n: _key(o.topic, o.values) for n, o in c.outputs().items()} for c in self.cores}
        routes = self._wiring()
        # Per core, per output name: its key and who receives it (one lookup per message).
        self._outlets = {
            id(c): {n: (key, routes.get((id(c), n), [])) for n, key in self.keys[id(c)].items()} for c in self.cores
        }
        self.seq: dict[str, int] = {}
        params = {f"{c.service}/{c.instance}": c.params.as_dict() for c in self.cores}
        self.recorder = Recorder(recordings_dir, self.clock, params)
        self.answers = SyntheticAnswers(who.susceptibility, who.seed + 1)
        self.frame_ns = round(NS_PER_S / self.physics.p.rate_hz)
        self.frames = 0
        self._pending_answers: list[int] = []
        self._answer_for = 0  # administration the pending answers belong to
        self._next_answer_ns = 0
        self._protocol = protocol
        self._results: list[CallResult] = []
        self._wake_ns: int | None = None  # the experiment's next_wakeup_ns, kept by _after_experiment
        self.done = False

    # --- wiring

    def _wiring(self) -> dict[tuple[int, str], list[Callable[[Received[Any]], None]]]:
        """Who receives each core's outputs, by (core, output name): what the bus would deliver."""
        cueing, input_, physics, experiment = (
            self.inbox[id(c)] for c in (self.cueing, self.input, self.physics, self.experiment)
        )
        return {
            (id(self.physics), "state"): [
                lambda item: cueing.put_latest("state", item),
                lambda item: input_.put_latest("state", item),
                lambda item: experiment.put_queued("vehicle", [item]),
            ],
            (id(self.physics), "events"): [lambda item: experiment.put_queued("events", [item])],
            (id(self.input), "controls"): [lambda item: physics.put_latest("controls", item)],
        }

    def _publish(self, core: Core, outputs: list[tuple[str, Message]]) -> None:
        if not outputs:
            return
        now, wall = self.clock.now_ns(), self.clock.wall_ns()  # the clock stands still meanwhile
        outlets, seq, write = self._outlets[id(core)], self.seq, self.recorder.write
        for name, msg in outputs:
            key, deliveries = outlets[name]
            n = seq.get(key, 0)
            msg.seq = n
            seq[key] = n + 1
            msg.stamp_ns = wall
            write(key, msg, wall)
            if deliveries:
                item = Received(msg, key, now, wall)
                for deliver in deliveries:
                    deliver(item)

    def _step(self, core: Core) -> None:
        inbox = self.inbox[id(core)]
        outputs = core.step(self.clock.now_ns(), inbox)
        inbox.clear_step()
        self._publish(core, outputs)

    def _carry_out(self, calls: list[Call]) -> None:
        now = self.clock.now_ns()
        for call in calls:
            if call.service == "physics":
                try:
                    result = self.physics.control(call.op, dict(call.args), now)
                    self._results.append(CallResult(call, True, True, result=result))
                except ControlError as exc:
                    self._results.append(CallResult(call, False, True, error=str(exc)))
            elif call.service == "recorder":
                self.recorder.call(call.op, dict(call.args))
            # platform: a simulated rig has no seat; arm/disarm/estop move nothing

    def _after_experiment(self, outputs: list[tuple[str, Message]]) -> None:
        self._publish(self.experiment, outputs + self.experiment.take_outputs())
        self._carry_out(self.experiment.take_calls())
        # Its wake-up time depends on its own state only, which nothing but its step, control and
        # open_session change, and each is followed by this: asked once here, not every frame.
        self._wake_ns = self.experiment.next_wakeup_ns(self.clock.now_ns())

    # --- running

    def start(self) -> None:
        now = self.clock.now_ns()
        for core in self.cores:
            self._publish(core, core.start(now))
        # The session of this (possibly shortened) protocol, as the 'start' operation opens one.
        self.experiment.open_session(now, self.who.code, self._protocol, new=True, info=self.who.info)
        self._after_experiment([])

    def frame(self) -> None:
        """One physics frame and whatever the experiment does at its time."""
        self.clock.set(self.frames * self.frame_ns)
        now = self.clock.now_ns()
        self._step(self.physics)  # takes the newest controls
        self.physics.control("step", {"n": 1}, now)
        self._publish(self.physics, self.physics.take_outputs())
        self._step(self.cueing)
        self._step(self.input)  # its controls drive the next frame
        inbox = self.inbox[id(self.experiment)]
        wake = self._wake_ns
        if inbox.queued("events") or self._results or (wake is not None and wake <= now):
            inbox.put_call_results(self._results)
            self._results = []
            outputs = self.experiment.step(now, inbox)
            inbox.clear_step()
            self._after_experiment(outputs)
        self._operate(now)
        self.frames += 1
        engine = self.experiment.engine
        if engine is None or not engine.running:
            self.done = True
            self.recorder.stop("session ended")
            if self.experiment.store is not None:
                self.experiment.store.close()

    def _operate(self, now: int) -> None:
        """What the experimenter does: reads the SSQ (synthetic answers, one item every
        ``ssq_item_s``) and ends a break that waits for them."""
        engine = self.experiment.engine
        if engine is None or not engine.running or engine.current is None:
            return
        step = engine.current
        if step.kind == "break" and step.duration_s == 0:
            self.experiment.control("continue", {}, now)
            self._after_experiment([])
            return
        if not step.is_questionnaire:
            return
        if self._answer_for != engine.administration:
            self._answer_for = engine.administration
            standing = step.location == "standing"
            self._pending_answers = self.answers.answers(engine.exposure_s(now), standing)
            self._next_answer_ns = now + round(self.ssq_item_s * NS_PER_S)
        if now < self._next_answer_ns:
            return
        item = engine.next_item()
        if item:
            args = {"administration": engine.administration, "item": item, "value": self._pending_answers[item - 1]}
            self.experiment.control("answer", args, now)
            self._after_experiment([])
            self._next_answer_ns = now + round(self.ssq_item_s * NS_PER_S)

    @property
    def sim_s(self) -> float:
        return self.clock.now_ns() / NS_PER_S


def _key(name: str, values: dict[str, str]) -> str:
    key = topic(name).key_for(RIG, **values)
    _TOPIC_OF_KEY[key] = name
    return key


# ----------------------------------------------------------------------------- the cohort


@dataclass
class CohortRun:
    sessions: list[SimulatedSession]
    wall_s: float
    cpu_s: float  # this process's CPU time: what the run cost on a machine shared with others
    sim_s: float  # the sessions' simulated time, added up (run one after another in a lab)

    @property
    def speed_up(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def speed_up_per_cpu(self) -> float:
        return self.sim_s / self.cpu_s if self.cpu_s > 0 else math.inf


def run_cohort(
    participants: list[Participant],
    protocol: Protocol,
    out: Path,
    ssq_item_s: float = SSQ_ITEM_S,
    track: str = "",
    progress: Callable[[int, float], None] | None = None,
) -> CohortRun:
    """Every participant's session, frame by frame together, until each has ended.

    ``progress(steps_done, sim_s)`` is told after each second of simulated time."""
    results_dir, recordings_dir = out / "results", out / "recordings"
    sessions = [SimulatedSession(p, protocol, results_dir, recordings_dir, ssq_item_s, track) for p in participants]
    started, cpu_started = time.perf_counter(), time.process_time()
    for s in sessions:
        s.start()
    running = list(sessions)
    frames = 0
    per_second = round(sessions[0].physics.p.rate_hz) if sessions else 90
    while running:
        for s in running:
            s.frame()
        running = [s for s in running if not s.done]
        frames += 1
        if progress is not None and frames % per_second == 0:
            done = sum((s.experiment.engine.index if s.experiment.engine else 0) for s in sessions)
            progress(done, sum(s.sim_s for s in sessions))
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu_started
    return CohortRun(sessions, wall, cpu, sum(s.sim_s for s in sessions))


# ----------------------------------------------------------------------------- command


def add_simulate(actions: Any) -> None:
    """``experiment simulate``, added by :func:`register` below to the ``experiment`` command's actions."""
    p = actions.add_parser(
        "simulate", help="dry-run the study: N scripted drivers with synthetic SSQ answers, results and report"
    )
    p.add_argument("--participants", type=int, default=6, help="how many simulated participants (default 6)")
    p.add_argument("--seed", type=int, default=1, help="seed of the cohort's styles and answers (default 1)")
    p.add_argument("--out", metavar="DIR", default="simulated", help="output folder (default ./simulated)")
    p.add_argument("--protocol", default="study", help="shipped protocol name (study, demo) or a TOML file")
    p.add_argument("--track", default="", help="track file for physics (default: the study's highway)")
    p.add_argument("--laps", type=int, help="drive only the first N laps of the protocol")
    p.add_argument("--familiarise-s", type=float, help="familiarisation length, s (the protocol's otherwise)")
    p.add_argument("--max-lap-s", type=float, help="end each lap after this long, s (quick runs, tests)")
    p.add_argument("--ssq-item-s", type=float, default=SSQ_ITEM_S, help=f"time per SSQ item, s ({SSQ_ITEM_S:g})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from drivesim.services.experiment.report import write_report

    if args.participants < 1:
        print("drivesim: --participants must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    if (out / "results").exists() and any((out / "results").rglob("log.jsonl")):
        print(f"drivesim: {out / 'results'} already holds sessions; give another --out", file=sys.stderr)
        return 2
    protocol = shortened(load_protocol(args.protocol), args.laps, args.familiarise_s, args.max_lap_s)
    people = cohort(args.participants, args.seed)
    steps = len(protocol.steps) * len(people)
    bar = tqdm(total=steps, unit="step", desc="simulating", disable=args.no_progress or None, file=sys.stderr)
    shown = 0

    def progress(done: int, sim_s: float) -> None:
        nonlocal shown
        bar.update(done - shown)
        shown = done
        bar.set_postfix_str(f"{sim_s / 60:.1f} simulated min")

    run = run_cohort(people, protocol, out, args.ssq_item_s, args.track, progress)
    bar.update(steps - shown)
    bar.close()
    for s in run.sessions:
        p = s.who
        print(
            f"{p.code}: cruise {p.cruise_speed:.1f} m/s, steering noise {p.steering_noise_deg:.2f}°, "
            f"reaction lag {p.reaction_lag_s:.2f} s, comfort {p.max_lateral_accel:.1f} m/s²; "
            f"{s.sim_s / 60:.1f} min simulated, {len(s.recorder.files)} recording(s)"
        )
    written = write_report(out / "results", out)
    for path in written:
        print(f"wrote {path}")
    print(
        f"simulated {run.sim_s / 60:.1f} min of sessions ({len(people)} participants) in {run.wall_s:.1f} s: "
        f"{run.speed_up:.0f}× faster than real time "
        f"({run.cpu_s:.1f} s of CPU: {run.speed_up_per_cpu:.0f}× per CPU second)"
    )
    return 0


def register(sub: Any, rig_options: Callable[[argparse.ArgumentParser], None]) -> None:
    """The ``experiment`` command: the experiment's own actions (``run``, ``report``) plus
    ``simulate``, which runs a cohort in lockstep and so lives here, above the services."""
    from drivesim.services.experiment import console

    add_simulate(console.register(sub, rig_options))
