"""Field-by-field comparison of replayed messages with recorded ones, per key.

Floats are compared **bit for bit** (``struct`` of the float64; ``-0.0`` differs from ``0.0``) except
where :data:`TOLERANCES` says otherwise; ints, strings, bools, enums and list lengths exactly.
Excluded, because they are not the cores' output:

- ``platform/state`` ``write_stamp_ns``: the wall clock (``time.time_ns``) when the serial write
  happened, read on purpose from the real clock; only whether a write happened (zero or not) is
  compared.

``seq`` and ``stamp_ns`` are compared too (listed after the core's own fields): the replay stamps
them as the shells do (per-key counter, the lockstep clock), so they check that each message was
published at the same time and in the same count.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from tests.replay.stack import PLATFORM_STATE, Record

# key → field path → absolute tolerance. The delivered pose comes out of the platform's Kalman
# filter on the motor read-back, whose last bits may depend on the platform's libm (its dt**n) and
# differ from the reference's (recorded when filterpy ran the filter); 1e-9 rad is 6e-8 degrees.
TOLERANCES: dict[str, dict[str, float]] = {
    PLATFORM_STATE: {"delivered.pitch": 1e-9, "delivered.roll": 1e-9, "delivered.yaw": 1e-9},
}
PUBLISHER_FIELDS = ("stamp_ns", "seq")
MASKED: dict[str, dict[str, Any]] = {
    PLATFORM_STATE: {"write_stamp_ns": lambda v: v != 0},
}


@dataclass(frozen=True)
class FieldDiff:
    path: str
    recorded: Any
    replayed: Any

    def text(self) -> str:
        delta = ""
        if isinstance(self.recorded, float) and isinstance(self.replayed, float):
            delta = f" (Δ {self.replayed - self.recorded:+.3e})"
        return f"{self.path}: recorded {self.recorded!r}, replayed {self.replayed!r}{delta}"


@dataclass
class StreamDiff:
    """The first differing message of one key, and how many differ in all."""

    key: str
    index: int  # position of the message on its key (0-based)
    frame: int | None
    fields: list[FieldDiff]
    messages_differing: int
    recorded_count: int
    replayed_count: int

    def text(self) -> str:
        where = f"message {self.index}" + (f" (frame {self.frame})" if self.frame is not None else "")
        lines = [
            f"{self.key}: first difference at {where}; {self.messages_differing} of {self.recorded_count} "
            f"recorded messages differ (replay published {self.replayed_count})"
        ]
        if self.fields:
            lines.append(f"  first field: {self.fields[0].text()}")
            for f in self.fields[1:8]:
                lines.append(f"  also:        {f.text()}")
            if len(self.fields) > 8:
                lines.append(f"  ... and {len(self.fields) - 8} more fields of that message")
        return "\n".join(lines)


@dataclass
class Report:
    diffs: list[StreamDiff] = field(default_factory=list)
    compared: dict[str, int] = field(default_factory=dict)  # key → messages compared

    @property
    def ok(self) -> bool:
        return not self.diffs

    def text(self) -> str:
        if self.ok:
            return "identical: " + ", ".join(f"{k} ({n})" for k, n in sorted(self.compared.items()))
        return "\n".join(d.text() for d in self.diffs)


def _same_float(a: float, b: float, tol: float | None) -> bool:
    if tol is None:
        return struct.pack("<d", a) == struct.pack("<d", b)
    return math.isfinite(a) and math.isfinite(b) and abs(a - b) <= tol


def diff_values(recorded: Any, replayed: Any, path: str = "", key: str = "") -> list[FieldDiff]:
    """Every differing leaf of two decoded wire maps, with dotted paths (``pose.pitch``, ``motor_targets.1``)."""
    mask = MASKED.get(key, {}).get(path)
    if mask is not None:
        recorded, replayed = mask(recorded), mask(replayed)
    if isinstance(recorded, dict) and isinstance(replayed, dict):
        out: list[FieldDiff] = []
        names = [*recorded, *(k for k in replayed if k not in recorded)]
        if not path:  # the publisher's stamp and counter after the core's own fields
            names = [k for k in names if k not in PUBLISHER_FIELDS] + [k for k in names if k in PUBLISHER_FIELDS]
        for k in names:
            sub = f"{path}.{k}" if path else str(k)
            if k not in recorded or k not in replayed:
                out.append(FieldDiff(sub, recorded.get(k, "<absent>"), replayed.get(k, "<absent>")))
            else:
                out += diff_values(recorded[k], replayed[k], sub, key)
        return out
    if isinstance(recorded, list) and isinstance(replayed, list):
        if len(recorded) != len(replayed):
            return [FieldDiff(f"{path} (length)", len(recorded), len(replayed))]
        out = []
        for i, (a, b) in enumerate(zip(recorded, replayed, strict=True)):
            out += diff_values(a, b, f"{path}.{i}", key)
        return out
    if isinstance(recorded, float) and isinstance(replayed, float):
        same = _same_float(recorded, replayed, TOLERANCES.get(key, {}).get(path))
    else:
        same = type(recorded) is type(replayed) and recorded == replayed
    return [] if same else [FieldDiff(path, recorded, replayed)]


def compare(recorded: Iterable[Record], replayed: Iterable[Record], keys: Iterable[str]) -> Report:
    """Compare the messages of each of ``keys``, in order, between the recording and the replay."""
    rec_by: dict[str, list[Record]] = {}
    rep_by: dict[str, list[Record]] = {}
    for r in recorded:
        rec_by.setdefault(r.key, []).append(r)
    for r in replayed:
        rep_by.setdefault(r.key, []).append(r)
    report = Report()
    for key in keys:
        a, b = rec_by.get(key, []), rep_by.get(key, [])
        report.compared[key] = len(a)
        first: StreamDiff | None = None
        differing = 0
        for i in range(max(len(a), len(b))):
            if i >= len(a) or i >= len(b):
                differing += 1
                if first is None:
                    only_replayed = i >= len(a)
                    extra = (b if only_replayed else a)[i].message()
                    what = FieldDiff("(message)", "<absent>", "<present>")
                    if not only_replayed:
                        what = FieldDiff("(message)", "<present>", "<absent>")
                    first = StreamDiff(key, i, extra.frame, [what], 0, len(a), len(b))
                continue
            if a[i].payload == b[i].payload:
                continue  # the same bytes: the same message, bit for bit
            ma, mb = a[i].message(), b[i].message()
            fields = diff_values(ma.to_map(), mb.to_map(), key=key)
            if fields:
                differing += 1
                if first is None:
                    first = StreamDiff(key, i, ma.frame, fields, 0, len(a), len(b))
        if first is not None:
            first.messages_differing = differing
            report.diffs.append(first)
    return report
