"""The SMC3 emulator as a service: a real pseudo-terminal speaking the protocol byte for byte.

The embedded default runs it in its own process so the platform service reaches it through
pyserial exactly as it would reach the real control box, and so the seat's emulated position
survives a platform restart. Its control queryable injects faults: ``unplug``, ``replug``,
``stuck`` {motor, on}, ``miswired`` {motor, on}, ``garbage`` {hex}; ``state`` reports the motors.

``frames`` {since_index, max} reads back what the "hardware" executed, for tests: the target
updates the firmware received, one entry per host write of all three channels, as
``[time_s, A, B, C]`` (emulator monotonic seconds of the first of the three frames, then the
counts by channel letter; map them to motors with the kinematics' ``motor.channel``). At most
``max`` entries (default and ceiling 2000) from index ``since_index`` on; the reply's
``next_index`` is where to continue, ``total`` how many there are so far, and ``incomplete``
counts target frames that did not come as part of a full A, B, C triple (never expected from
the platform service, which writes the three together).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivesim.common.config import Params, param
from drivesim.common.messages import Message
from drivesim.common.runtime import ControlError, Core, Inbox
from drivesim.services.platform.emulator import ReceivedFrame, Smc3Emulator
from drivesim.services.platform.service import DEFAULT_PORT

FRAMES_CHUNK = 2000  # writes per `frames` reply (about 60 kB of JSON)


@dataclass
class EmulatorParams(Params):
    link: str = param(DEFAULT_PORT, "path of the symlink to the pty (what the platform opens)", live=False)
    initial_counts: list[float] = param([512.0, 512.0, 512.0], "motor positions at power-up, counts", live=False)
    speed_counts_s: float = param(1200.0, "motor speed, counts/s (80°/s at 15 counts/°)", min=1.0, max=10000.0,
                                  live=False)  # fmt: skip


class EmulatorService(Core):
    service = "emulator"
    params_type = EmulatorParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        assert isinstance(params, EmulatorParams)
        if len(params.initial_counts) != 3:
            raise ValueError("initial_counts needs three values")
        self.emulator = Smc3Emulator(
            params.link, initial_counts=params.initial_counts, speed_counts_s=params.speed_counts_s
        )
        self._scanned = 0  # how many of the emulator's received frames are grouped into writes
        self._writes: list[list[float]] = []  # [time_s, A, B, C] per complete target triple
        self._partial: dict[str, ReceivedFrame] = {}
        self._incomplete = 0

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        self.emulator.start()
        return []

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        return now_ns + 100_000_000

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        return []

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        self.emulator.stop()
        return []

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        emu = self.emulator
        if op == "unplug":
            emu.unplug()
        elif op == "replug":
            emu.replug()
        elif op in ("stuck", "miswired"):
            motor = int(args.get("motor", 0))
            if motor not in (0, 1, 2):
                raise ControlError("motor must be 0, 1 or 2")
            on = bool(args.get("on", True))
            (emu.set_stuck if op == "stuck" else emu.set_miswired)(motor, on)
        elif op == "garbage":
            try:
                emu.inject_garbage(bytes.fromhex(str(args.get("hex", "ff00ff"))))
            except ValueError as exc:
                raise ControlError(f"garbage needs hex bytes: {exc}") from None
        elif op == "frames":
            return self._frames(args)
        elif op != "state":
            raise ControlError(
                f"unknown operation {op!r}; emulator knows unplug, replug, stuck, miswired, garbage, state, frames"
            )
        return self.status_detail()

    def _frames(self, args: dict[str, Any]) -> dict[str, Any]:
        try:
            since = int(args.get("since_index", 0))
            limit = int(args.get("max", FRAMES_CHUNK))
        except (TypeError, ValueError) as exc:
            raise ControlError(f"frames needs integer since_index and max: {exc}") from None
        if since < 0 or limit < 1:
            raise ControlError("frames needs since_index >= 0 and max >= 1")
        self._group_writes()
        chunk = self._writes[since : since + min(limit, FRAMES_CHUNK)]
        return {
            "frames": [list(w) for w in chunk],
            "next_index": since + len(chunk),
            "total": len(self._writes),
            "incomplete": self._incomplete,
        }

    def _group_writes(self) -> None:
        """Fold newly received target frames into whole writes (A, B and C each once)."""
        received = self.emulator.received
        for f in received[self._scanned :]:
            if not f.is_target:
                continue
            if f.cmd in self._partial:  # a channel again before the triple was whole
                self._incomplete += len(self._partial)
                self._partial.clear()
            self._partial[f.cmd] = f
            if len(self._partial) == 3:
                first = min(self._partial.values(), key=lambda g: g.time_s)
                self._writes.append([first.time_s, *(self._partial[c].value16 for c in "ABC")])
                self._partial.clear()
        self._scanned = len(received)

    def status_detail(self) -> dict[str, Any]:
        emu = self.emulator
        return {
            "link": str(emu.link_path),
            "positions": list(emu.positions),
            "targets": list(emu.targets),
            "frames": len(emu.received),
            "target_frames": len(emu.target_frames()),
            "plugged": emu.slave_name is not None,
        }
