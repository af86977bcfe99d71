"""A test publisher: three message types at a fixed rate, a known number of each, then silence.

Run by the real `drivesim run tests.recorder.burst:Burst`; its status says how many it sent, so
a test can hold the recording against the publisher's own sequence counters. It starts only once
a subscriber (the recorder) is reachable on every key: what a session publishes before Zenoh has
routed the subscription to it goes nowhere, and that is discovery, not the recorder, at work.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivesim.common.bus import Bus
from drivesim.common.config import Params, param
from drivesim.common.messages import Controls, GearSelector, Message, PhysicsEvent, PhysicsEventKind, WheelFeedback
from drivesim.common.runtime import Core, Inbox, Output

OUTPUT_TOPICS = ("controls", "wheel_feedback", "physics_events")


@dataclass
class BurstParams(Params):
    rate_hz: float = param(1000.0, "messages per second on each key", unit="Hz", min=1, max=5000)
    count: int = param(1000, "messages per key, then stop publishing", min=1)


class Burst(Core):
    service = "burst"
    params_type = BurstParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.sent = 0
        self._next = 0
        self._probes: list[Any] = []
        self._ready = False

    @property
    def p(self) -> BurstParams:
        assert isinstance(self.params, BurstParams)
        return self.params

    def outputs(self) -> dict[str, Output]:
        return {name: Output(name) for name in OUTPUT_TOPICS}

    def attach(self, bus: Bus) -> None:
        # Probe publishers on the same keys: their matching status is the route our puts will take.
        self._probes = [bus.session.declare_publisher(bus.key(name)) for name in OUTPUT_TOPICS]

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        if self.sent >= self.p.count:
            return None
        if not self._ready:
            self._ready = all(p.matching_status.matching for p in self._probes)
            if not self._ready:
                return now_ns + 10_000_000
        if self._next == 0:
            self._next = now_ns
        return self._next

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        if not self._ready or self.sent >= self.p.count or now_ns < self._next:
            return []
        self._next += int(1e9 / self.p.rate_hz)
        i = self.sent
        self.sent += 1
        return [
            (
                "controls",
                Controls(
                    frame=i,
                    steering_wheel_angle=0.001 * (i % 500),
                    throttle=0.5,
                    brake=0.0,
                    throttle_raw=0.5,
                    brake_raw=0.0,
                    gear_selector=GearSelector.DRIVE,
                    buttons=["a"] if i % 2 else [],
                    source="burst",
                ),
            ),
            ("wheel_feedback", WheelFeedback(frame=i, frequency_hz=20.0, magnitude=(i % 100) / 100)),
            (
                "physics_events",
                PhysicsEvent(frame=i, kind=PhysicsEventKind.LAP, sim_time=i / 1000, lap=i, detail={"n": i}),
            ),
        ]

    def status_detail(self) -> dict[str, Any]:
        return {"sent": self.sent, "done": self.sent >= self.p.count, "ready": self._ready}
