"""Late, duplicate and lost packets, from the sender's own counter or clock.

UDP does not keep order. Where a format carries a counter (the JSON ``packet_seq``) or a clock
(LFS OutSim ``Time``, u32 ms, which wraps after ≈ 49.7 days), a packet not newer than the
newest one accepted is dropped: equal is a duplicate, older is late (out of order). Gaps count
as lost: for a counter, every missing number; for a clock, the gap over the smallest step seen
(the sender's period, e.g. OutSim Delay), rounded.
"""

from __future__ import annotations

from dataclasses import dataclass

WRAP_32 = 1 << 32


@dataclass
class Verdict:
    accept: bool
    why: str = ""  # "duplicate" or "late" when refused
    lost: int = 0  # packets missing before this one


class OrderTracker:
    def __init__(self) -> None:
        self.newest: int | None = None
        self.period: int | None = None  # ms32: the smallest step seen

    def reset(self) -> None:
        """A new stream (after silence): the sender may have restarted its counter."""
        self.newest = None
        self.period = None

    def check(self, order: int, kind: str) -> Verdict:
        if self.newest is None:
            self.newest = order
            return Verdict(True)
        if kind == "ms32":
            step = (order - self.newest) % WRAP_32
            if step == 0:
                return Verdict(False, "duplicate")
            if step >= WRAP_32 // 2:  # serial-number arithmetic: behind the newest
                return Verdict(False, "late")
            self.period = step if self.period is None else min(self.period, step)
            lost = max(0, round(step / self.period) - 1)
        else:
            step = order - self.newest
            if step == 0:
                return Verdict(False, "duplicate")
            if step < 0:
                return Verdict(False, "late")
            lost = step - 1
        self.newest = order
        return Verdict(True, lost=lost)
