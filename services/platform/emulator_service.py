"""The SMC3 emulator as a service: a real pseudo-terminal speaking the protocol byte for byte.

The embedded default runs it in its own process so the platform service reaches it through
pyserial exactly as it would reach the real control box, and so the seat's emulated position
survives a platform restart. Its control queryable injects faults: ``unplug``, ``replug``,
``stuck`` {motor, on}, ``miswired`` {motor, on}, ``garbage`` {hex}; ``state`` reports the motors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivesim.common.config import Params, param
from drivesim.common.messages import Message
from drivesim.common.runtime import ControlError, Core, Inbox
from drivesim.services.platform.emulator import Smc3Emulator
from drivesim.services.platform.service import DEFAULT_PORT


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
        elif op != "state":
            raise ControlError(f"unknown operation {op!r}; emulator knows unplug, replug, stuck, miswired, garbage")
        return self.status_detail()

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
