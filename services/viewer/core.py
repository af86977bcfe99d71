"""ViewerCore: what the viewer makes of what it is shown, with no bus, server or clock of its own.

It takes the operator's actions (as control queries to the platform or the experiment, and
their outcomes as recorded ``viewer/actions``), the newest frames, the driver page's drawn-frame
reports and the headset's XR reports (the visual–vestibular skew, one recorded ``xr_frames``
batch per page per step), and the physics and platform events, and turns them at its own rate
into the operator page's :class:`Snapshot` and the headset's study overlay. The service
(:mod:`.service`) owns the bus, the subscriptions, the web servers and the clock, and feeds each
step a :class:`ViewerInputs`; tests drive this object directly.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivesim.common.clock import RateKeeper
from drivesim.common.messages import (
    ExperimentPhaseKind,
    ExperimentState,
    Message,
    OperatorAction,
    PhysicsEvent,
    PhysicsEventKind,
    PlatformEvent,
    PlatformState,
    VehicleState,
    XrFrames,
)
from drivesim.common.runtime import Call, CallResult, ControlError
from drivesim.common.ssq_items import SSQ_ITEMS
from drivesim.common.world.vehicle import GRAVITY
from drivesim.services.viewer.skew import SkewMeter

# action name -> (service the action commands, op)
ACTIONS: dict[str, tuple[str, str]] = {
    "arm": ("platform", "arm"),
    "park": ("platform", "disarm"),
    "estop": ("platform", "estop"),
    "reset": ("platform", "reset"),
    "use": ("platform", "use"),
    "experiment_start": ("experiment", "start"),
    "experiment_continue": ("experiment", "continue"),
    "experiment_abort": ("experiment", "abort"),
}


@dataclass(frozen=True)
class DrawnReport:
    """The driver page drew a frame."""

    frame: int
    drawn_ns: int  # the page's wall clock when it drew
    received_ns: int  # the server's wall clock when the report arrived
    client: int


@dataclass(frozen=True)
class XrReport:
    """One XR frame of a page in a headset (see :class:`~drivesim.common.messages.XrFrames`)."""

    client: int
    xr_frame: int
    display_ns: int  # the page's wall clock at the frame's predicted display time
    drawn: int
    newest: int
    predicted_ms: float
    views: int
    seat_frame: int
    seat_pitch: float
    seat_roll: float
    compensation: str
    frame_rate_hz: float


@dataclass
class Snapshot:
    """What the operator view shows, taken by the core's step."""

    now_ns: int
    vehicle: VehicleState | None = None
    platform: PlatformState | None = None
    experiment: ExperimentState | None = None
    plot_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plot: dict[str, np.ndarray] = field(default_factory=dict)
    cueing_instances: tuple[str, ...] = ()
    events: tuple[str, ...] = ()
    last_action: str = ""
    driver: str = ""
    sources: tuple[str, ...] = ()  # telemetry sources feeding the rig: name, packet rate, what they lack


@dataclass
class ViewerInputs:
    """One step's worth of what the service gathered. The frame fields are filled only on a step
    that is :meth:`ViewerCore.due` (the shell pulls frames at the core's rate)."""

    wall_ns: int = 0
    call_results: list[CallResult] = field(default_factory=list)
    physics_events: list[PhysicsEvent] = field(default_factory=list)
    platform_events: list[PlatformEvent] = field(default_factory=list)
    experiment: ExperimentState | None = None
    vehicle: VehicleState | None = None  # the newest vehicle state since the last due step
    platform_states: list[PlatformState] = field(default_factory=list)  # every one since (the skew's write log)
    drawn: list[DrawnReport] = field(default_factory=list)
    xr: list[XrReport] = field(default_factory=list)
    operator_open: bool = False  # an operator page is open: build its snapshot
    driver_clients: int = 0
    driver_url: str = ""
    cpu_percent: float = 0.0
    sources: tuple[str, ...] = ()


@dataclass(frozen=True)
class Notice:
    """An action's outcome, for the operator page's notification."""

    title: str
    outcome: str
    ok: bool


@dataclass
class ViewerStep:
    """What one step made: messages to publish, the operator page's snapshot (None: not due or
    no page open), the headset's study overlay (None: unchanged) and outcome notices."""

    messages: list[tuple[str, Message]]
    snapshot: Snapshot | None = None
    study: dict[str, Any] | None = None
    notices: list[Notice] = field(default_factory=list)


class XrTally:
    """The headset's frames so far, for the operator view and status."""

    def __init__(self, keep: int = 20_000) -> None:
        self.frames = 0
        self.drawn = 0
        self.stale = 0  # drawn a frame older than the newest the page had (must stay 0)
        self.views: collections.Counter[int] = collections.Counter()
        self.predicted_ms: collections.deque[float] = collections.deque(maxlen=keep)
        self.compensation = ""
        self.last_drawn: dict[int, int] = {}

    def add(self, r: XrReport) -> None:
        self.frames += 1
        self.views[r.views] += 1
        self.compensation = r.compensation
        if r.drawn >= 0:
            self.drawn += 1
            self.stale += r.drawn < r.newest
            self.predicted_ms.append(r.predicted_ms)
            self.last_drawn[r.client] = r.drawn

    def summary(self) -> dict[str, Any]:
        pred = sorted(self.predicted_ms)
        return {
            "frames": self.frames, "drawn": self.drawn, "stale": self.stale,
            "drawn_percent": round(100.0 * self.drawn / self.frames, 2) if self.frames else 0.0,
            "views_min": min(self.views) if self.views else 0, "views_max": max(self.views) if self.views else 0,
            "predicted_ms_p50": pred[len(pred) // 2] if pred else 0.0, "compensation": self.compensation,
        }  # fmt: skip


@dataclass
class _Request:
    action: str
    args: dict[str, Any]
    client: str
    requested_ns: int


class ViewerCore:
    def __init__(
        self,
        *,
        scene_rate_hz: float = 30.0,
        plot_window_s: float = 20.0,
        platform: str = "main",
        experiment: str = "main",
        pivot_from_eye: tuple[float, float, float] = (0.0, 0.0, -0.8),
    ) -> None:
        self.platform_instance = platform
        self.experiment_instance = experiment
        self.pivot_from_eye = list(pivot_from_eye)
        self.skew = SkewMeter()
        self.xr = XrTally()
        # The scene's grid; anchored by start() (or the first step), waited on by the shell's loop.
        self._scene = RateKeeper(scene_rate_hz, None)
        n = int(plot_window_s * scene_rate_hz) + 1
        self._plot: dict[str, collections.deque[float]] = {
            k: collections.deque(maxlen=n) for k in ("t", "fx", "fx_cue", "fy", "fy_cue", "speed")
        }
        self._requests: collections.deque[_Request] = collections.deque(maxlen=256)
        self._calls: list[Call] = []
        self._in_flight: dict[str, _Request] = {}
        self._outbox: list[tuple[str, Message]] = []
        self._notices: list[Notice] = []
        self._events: collections.deque[str] = collections.deque(maxlen=20)
        self._last_action = ""
        self._cueing: set[str] = set()
        self._platform: PlatformState | None = None
        self._vehicle: VehicleState | None = None
        self._seq = 0
        self._resets = 0
        self._study: dict[str, Any] = {}

    # ------------------------------------------------------------ actions

    def request_action(self, action: str, args: dict[str, Any], client: str, requested_ns: int) -> None:
        """A control from a page or the bus (any thread: a deque append); sent at the next step."""
        self._requests.append(_Request(action, dict(args), client, requested_ns))

    def _target(self, action: str) -> tuple[str, str, str]:
        service, op = ACTIONS[action]
        instance = self.platform_instance if service == "platform" else self.experiment_instance
        return service, instance, op

    def send_requests(self) -> None:
        """Turn the waiting requests into calls (an unknown action is recorded as refused)."""
        while self._requests:
            req = self._requests.popleft()
            if req.action not in ACTIONS:
                self._record(req, "", "", "", ok=False, answered=False, error=f"unknown action {req.action!r}")
                continue
            service, instance, op = self._target(req.action)
            self._seq += 1
            tag = f"{self._seq}"
            self._in_flight[tag] = req
            self._calls.append(Call(service, op, dict(req.args), instance=instance, tag=tag))
            self._last_action = f"{req.action} → {service}/{instance} {op} (asked)"

    def _results(self, results: list[CallResult]) -> None:
        for r in results:
            req = self._in_flight.pop(r.call.tag, None)
            if req is None:
                continue
            self._record(req, r.call.service, r.call.instance, r.call.op, r.ok, r.answered, r.error)

    def _record(self, req: _Request, service: str, instance: str, op: str, ok: bool, answered: bool,
                error: str) -> None:  # fmt: skip
        msg = OperatorAction(
            action=req.action, service=service, instance=instance, op=op, args=req.args, client=req.client,
            requested_ns=req.requested_ns, ok=ok, answered=answered, error=error,
        )  # fmt: skip
        self._outbox.append(("actions", msg))
        outcome = "done" if ok else (f"refused: {error}" if answered else f"no answer: {error}")
        self._last_action = f"{req.action} → {service}/{instance} {op}: {outcome}"
        self._notices.append(Notice(req.action.upper().replace("_", " "), outcome, ok))

    def take_calls(self) -> list[Call]:
        calls, self._calls = self._calls, []
        return calls

    def take_outputs(self) -> list[tuple[str, Message]]:
        out, self._outbox = self._outbox, []
        return out

    # ------------------------------------------------------------ the loop

    def start(self, now_ns: int) -> None:
        self._scene = RateKeeper(self._scene.rate_hz, None, start_ns=now_ns)

    def next_wakeup_ns(self) -> int:
        return self._scene.next_deadline_ns() if self._scene.start_ns is not None else 0

    def due(self, now_ns: int) -> bool:
        """Whether a step at ``now_ns`` updates the view (and so wants this step's frames)."""
        return now_ns >= self.next_wakeup_ns()

    def cueing_alive(self, instance: str, alive: bool) -> None:
        (self._cueing.add if alive else self._cueing.discard)(instance)

    def forget_frames(self) -> None:
        """No page is open any more: a page opened later starts afresh, its plots not across a gap."""
        self._vehicle, self._platform = None, None
        for history in self._plot.values():
            history.clear()

    def step(self, now_ns: int, inputs: ViewerInputs) -> ViewerStep:
        self._results(inputs.call_results)
        self.send_requests()
        self._take_events(inputs.physics_events, inputs.platform_events)
        if not self.due(now_ns):
            return ViewerStep(self.take_outputs(), notices=self._take_notices())
        self._scene.take(now_ns)  # after a stall: the grid's next point, never at once again
        for st in inputs.platform_states:
            self.skew.add_write(st.command_frame, st.write_stamp_ns)
            self._platform = st
        if inputs.vehicle is not None:
            self._vehicle = inputs.vehicle
        for rep in inputs.drawn:
            self.skew.add_drawn(rep.frame, rep.drawn_ns)
        self._take_xr(inputs.xr)
        self.skew.process(inputs.wall_ns)
        study = self._study_overlay(inputs.experiment)
        vehicle, pl = self._vehicle, self._platform
        if vehicle is not None:
            self._plot["t"].append(vehicle.sim_time)
            self._plot["fx"].append(vehicle.fx)
            self._plot["fy"].append(vehicle.fy)
            self._plot["speed"].append(vehicle.speed)
            self._plot["fx_cue"].append(GRAVITY * np.sin(pl.delivered.pitch) if pl else 0.0)
            self._plot["fy_cue"].append(GRAVITY * np.sin(pl.delivered.roll) if pl else 0.0)
        snapshot = None
        if inputs.operator_open:  # no page open: no scene work at all
            snapshot = Snapshot(
                now_ns=now_ns, vehicle=vehicle, platform=pl, experiment=inputs.experiment,
                plot_t=np.fromiter(self._plot["t"], float),
                plot={k: np.fromiter(v, float) for k, v in self._plot.items() if k != "t"},
                cueing_instances=self.cueing_instances(), events=tuple(self._events),
                last_action=self._last_action, driver=self._driver_text(inputs), sources=inputs.sources,
            )  # fmt: skip
        return ViewerStep(self.take_outputs(), snapshot, study, self._take_notices())

    def cueing_instances(self) -> tuple[str, ...]:
        """The live cueing instances, and the one the platform follows even if not seen alive."""
        cueing = set(self._cueing)
        if self._platform is not None and self._platform.active_source:
            cueing.add(self._platform.active_source)
        return tuple(sorted(cueing))

    def _take_notices(self) -> list[Notice]:
        notices, self._notices = self._notices, []
        return notices

    def _take_events(self, physics: list[PhysicsEvent], platform: list[PlatformEvent]) -> None:
        for ev in physics:
            if ev.kind is PhysicsEventKind.RESET:
                self._resets += 1  # the headset fades to black and back
            text = f"{ev.kind.value} at frame {ev.frame}"
            if ev.kind is PhysicsEventKind.LAP:
                text += f" (lap {ev.lap}, {ev.lap_time:.1f} s)"
            self._events.append(text)
        for pe in platform:
            self._events.append(f"platform {pe.from_mode.value} → {pe.to_mode.value} ({pe.reason})")

    def _take_xr(self, reports: list[XrReport]) -> None:
        """The headset's frame reports: one recorded message per page per step, the skew's draws."""
        by_client: dict[int, list[XrReport]] = {}
        for r in reports:
            by_client.setdefault(r.client, []).append(r)
            if r.drawn >= 0 and r.drawn != self.xr.last_drawn.get(r.client):
                self.skew.add_drawn(r.drawn, r.display_ns)  # a new frame reached the display
            self.xr.add(r)
        for cid, rs in by_client.items():
            last = rs[-1]
            self._outbox.append(
                ("xr_frames", XrFrames(
                    frame=max(r.drawn for r in rs), client=cid, compensation=last.compensation,
                    pivot_from_eye=list(self.pivot_from_eye), frame_rate_hz=last.frame_rate_hz,
                    xr_frame=[r.xr_frame for r in rs], display_ns=[r.display_ns for r in rs],
                    drawn=[r.drawn for r in rs], newest=[r.newest for r in rs],
                    predicted_ms=[r.predicted_ms for r in rs], views=[r.views for r in rs],
                    seat_frame=[r.seat_frame for r in rs], seat_pitch=[r.seat_pitch for r in rs],
                    seat_roll=[r.seat_roll for r in rs],
                ))
            )  # fmt: skip

    def _study_overlay(self, experiment: ExperimentState | None) -> dict[str, Any] | None:
        """What the headset shows of the study: the SSQ item being asked, fades on reset and at the
        end; None when that has not changed since the last step."""
        question = ""
        if experiment is not None and experiment.waiting_for == "ssq" and 1 <= experiment.ssq_item <= len(SSQ_ITEMS):
            question = SSQ_ITEMS[experiment.ssq_item - 1]
        done = (ExperimentPhaseKind.FINISHED, ExperimentPhaseKind.ABORTED)
        ended = experiment is not None and experiment.kind in done
        study = {
            "ssq": question, "item": experiment.ssq_item if question and experiment else 0, "items": len(SSQ_ITEMS),
            "end": ended, "resets": self._resets,
        }  # fmt: skip
        if study == self._study:
            return None
        self._study = study
        return study

    def _driver_text(self, inputs: ViewerInputs) -> str:
        s = self.skew.summary()
        text = f"driver view: {inputs.driver_clients} page(s) at {inputs.driver_url or '—'}"
        if "frames_p50" in s:
            text += f"  \nvisual − seat skew p50 {s['frames_p50']} frames"
            if "ms_p50" in s:
                text += f" / {s['ms_p50']:.1f} ms, p99 {s['ms_p99']:.1f} ms"
        xr = self.xr.summary()
        if xr["frames"]:
            text += (
                f"  \nheadset: {xr['frames']} XR frames, {xr['drawn_percent']:.1f} % drawn, "
                f"{xr['views_min']}–{xr['views_max']} views, predicted p50 {xr['predicted_ms_p50']:.1f} ms, "
                f"compensation {xr['compensation']}"
            )
        return text + f"  \nviewer CPU {inputs.cpu_percent:.0f} %"

    # ------------------------------------------------------------ control and status

    def control(self, op: str, args: dict[str, Any], requested_ns: int) -> dict[str, Any]:
        """``action`` (queued and sent at once) and ``skew``; raises ControlError otherwise."""
        if op == "action":
            name = args.get("name")
            if name not in ACTIONS:
                raise ControlError(f"action must be one of {', '.join(ACTIONS)}")
            action_args = args.get("args", {})
            if not isinstance(action_args, dict):
                raise ControlError("args must be a table")
            self.request_action(str(name), action_args, str(args.get("client", "bus")), requested_ns)
            self.send_requests()
            return {"queued": name}
        if op == "skew":
            summary = self.skew.summary()
            samples = [[s.frame, s.frames, s.ms] for s in list(self.skew.samples)]
            if args.get("reset"):
                self.skew.reset()
            return {"summary": summary, "samples": samples if args.get("samples") else []}
        raise ControlError(f"unknown operation {op!r}; viewer knows action, skew, urls")

    def status_detail(self) -> dict[str, Any]:
        return {"skew": self.skew.summary(), "xr": self.xr.summary(), "cueing_instances": sorted(self._cueing)}
