"""Two small cores used only by the tests to exercise the runtime across real processes.

`Talker` publishes controls at a fixed rate; `Listener` counts what it receives and exposes the
count in its status. Both are test fixtures, not shipped services.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivesim.common.config import Params, param
from drivesim.common.messages import Controls, GearSelector, Message, WheelFeedback
from drivesim.common.runtime import ControlError, Core, Inbox, Input, Output


@dataclass
class TalkerParams(Params):
    rate_hz: float = param(50.0, "publish rate", unit="Hz", min=1, max=1000)
    throttle: float = param(0.25, "throttle value to publish", min=0.0, max=1.0)


class Talker(Core):
    service = "talker"
    params_type = TalkerParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self._next = 0

    def outputs(self) -> dict[str, Output]:
        return {"controls": Output("controls")}

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        if self._next == 0:
            self._next = now_ns
        return self._next

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        p: Any = self.params
        self._next += int(1e9 / p.rate_hz)
        msg = Controls(
            steering_wheel_angle=0.0,
            throttle=p.throttle,
            brake=0.0,
            throttle_raw=p.throttle,
            brake_raw=0.0,
            gear_selector=GearSelector.DRIVE,
            source="talker",
        )
        return [("controls", msg)]


@dataclass
class ListenerParams(Params):
    gain: float = param(1.0, "a live parameter", min=0.0, max=10.0)
    startup_only: int = param(3, "a parameter that cannot change while running", live=False)


class Listener(Core):
    service = "listener"
    params_type = ListenerParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.count = 0
        self.last_throttle = -1.0

    def inputs(self) -> dict[str, Input]:
        return {"controls": Input("controls", mode="queue", trigger=True)}

    def outputs(self) -> dict[str, Output]:
        return {"feedback": Output("wheel_feedback")}

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        for item in inbox.queued("controls"):
            self.count += 1
            self.last_throttle = item.msg.throttle
            out.append(("feedback", WheelFeedback(frequency_hz=float(self.count % 50), magnitude=0.0)))
        return out

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        if op == "count":
            return {"count": self.count}
        raise ControlError(f"unknown operation {op!r}")

    def status_detail(self) -> dict[str, Any]:
        return {"count": self.count, "last_throttle": self.last_throttle}
