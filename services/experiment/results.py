"""Session results that survive a crash.

Layout under the results folder::

    <results>/<participant>/s<N>/log.jsonl    every record as it happens, appended and fsynced
                                 session.json the session summarised from the log (atomic rewrite)
                                 ssq.csv      one row per SSQ administration, all subscales, with how
                                              the lap it follows crashed, its FMS ratings and its
                                              driving measures (SDLP, speed, lane exceedances,
                                              steering reversals; measures.py) (atomic)

The log is the truth: the summary and the table are derived from it and rewritten whole (temp
file, fsync, rename), so a crash leaves either the old or the new version, never half of one.
A torn last line (killed mid-write) is cut off when the session is opened again.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from pathlib import Path
from typing import Any

from drivesim.services.experiment import ssq
from drivesim.services.experiment.measures import MEASURE_COLUMNS

LOG = "log.jsonl"
SUMMARY = "session.json"
TABLE = "ssq.csv"
_SESSION_DIR = re.compile(r"^s(\d+)$")

CSV_COLUMNS = [
    "session",
    "participant",
    "protocol",
    "administration",
    "label",
    "trial",
    "ended_by",
    "after_crash",
    "crash_cause",
    "location",
    "exposure_s",
    "session_s",
    "lap_time",
    "fms_ratings",
    "fms_last",
    "key_version",
    "nausea",
    "oculomotor",
    "disorientation",
    "total",
    "raw_nausea",
    "raw_oculomotor",
    "raw_disorientation",
    *[f"item_{i:02d}" for i in range(1, ssq.N_ITEMS + 1)],
    *MEASURE_COLUMNS,  # of the lap the SSQ follows; empty for an SSQ that follows none
    "synthetic",  # true: the answers come from a simulation (drivesim experiment simulate), not a person
]


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` so a reader (or a crash) sees the old or the new file whole."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself must reach the disk
    finally:
        os.close(dir_fd)


def read_log(path: Path) -> list[dict[str, Any]]:
    """Every complete record of a log; a torn last line is ignored."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break  # only the last line can be torn: nothing valid follows it
    return records


def _cut_torn_tail(path: Path) -> None:
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as f:
            f.truncate(end)
            os.fsync(f.fileno())


class SessionStore:
    """One session's folder: the append-only log and the derived files."""

    def __init__(self, folder: Path, session: str, participant: str) -> None:
        self.folder = folder
        self.session = session
        self.participant = participant
        self.folder.mkdir(parents=True, exist_ok=True)
        self.log_path = folder / LOG
        if self.log_path.exists():
            _cut_torn_tail(self.log_path)
        self._log = open(self.log_path, "a", encoding="utf-8")  # noqa: SIM115 (open for the session)

    @classmethod
    def open(cls, root: Path, participant: str, new: bool = False) -> tuple[SessionStore, list[dict[str, Any]]]:
        """The participant's unfinished session (and its records) or, if none or ``new``, a new one."""
        base = root / participant
        numbers = sorted(
            int(m.group(1)) for p in (base.iterdir() if base.is_dir() else []) if (m := _SESSION_DIR.match(p.name))
        )
        if numbers and not new:
            last = base / f"s{numbers[-1]}"
            records = read_log(last / LOG)
            if records and not any(r.get("type") == "end" for r in records):
                return cls(last, f"{participant}-s{numbers[-1]}", participant), records
        n = (numbers[-1] if numbers else 0) + 1
        return cls(base / f"s{n}", f"{participant}-s{n}", participant), []

    def append(self, records: list[dict[str, Any]]) -> None:
        """Append and fsync: once this returns, the records survive a crash of the process or host."""
        if not records:
            return
        self._log.write("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
        self._log.flush()
        os.fsync(self._log.fileno())

    def write_derived(self) -> None:
        records = read_log(self.log_path)
        summary = summarise(records)
        write_atomic(self.folder / SUMMARY, json.dumps(summary, indent=2, sort_keys=True) + "\n")
        write_atomic(self.folder / TABLE, ssq_table(summary["ssq"]))

    def close(self) -> None:
        self._log.close()


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The session as one JSON document, from its log."""
    head = next((r for r in records if r.get("type") == "session"), {})
    end = next((r for r in records if r.get("type") == "end"), None)
    laps: dict[int, float] = {}
    for r in records:
        if r.get("type") == "lap":
            laps[int(r["trial"])] = float(r["lap_time"])
    last = records[-1] if records else {}
    return {
        "session": head.get("session", ""),
        "participant": head.get("participant", ""),
        "participant_info": head.get("participant_info", {}),
        "synthetic": bool(head.get("synthetic", False)),
        "protocol": head.get("protocol", {}),
        "key_version": head.get("key_version", ssq.KEY_VERSION),
        "status": end["status"] if end else "running",
        "end_reason": end["reason"] if end else "",
        "exposure_s": last.get("exposure_s", 0.0),
        "session_s": last.get("session_s", 0.0),
        "lap_times": {str(k): v for k, v in sorted(laps.items())},
        "crashes": [r for r in records if r.get("type") == "crash"],
        "trials": [r for r in records if r.get("type") == "trial_end"],
        "resumes": sum(1 for r in records if r.get("type") == "resume"),
        "fms": [{k: r[k] for k in ("trial", "value", "exposure_s")} for r in records if r.get("type") == "fms"],
        "ssq": ssq_with_lap_context(records),
    }


def crash_cause(crash: dict[str, Any]) -> str:
    """What a crash record says happened: the physics reason (``barrier``, ``off_road``) or ``operator``."""
    if crash.get("source") == "physics":
        return str(crash.get("cause") or "physics")
    return str(crash.get("source") or "crash")


def ssq_with_lap_context(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The SSQ records, each with what happened in the lap it follows: ``crash_cause`` (why the lap
    ended in a crash; '' when it did not) and ``fms_ratings`` (the FMS ratings given in that lap
    since its previous SSQ, in order; a lap driven again after a restart keeps the ones already given)."""
    out = []
    causes: dict[int, str] = {}  # trial -> cause of its last crash not yet followed by an SSQ
    fms: dict[int, list[int]] = {}  # trial -> ratings not yet followed by an SSQ
    measures: dict[int, dict[str, Any]] = {}  # trial -> its driving measures, from its last trial_end
    for r in records:
        kind = r.get("type")
        if kind == "trial_end" and "measures" in r:
            measures[int(r["trial"])] = r["measures"]
        elif kind == "crash":
            causes[int(r["trial"])] = crash_cause(r)
        elif kind == "fms":
            fms.setdefault(int(r["trial"]), []).append(int(r["value"]))
        elif kind == "ssq":
            trial = int(r.get("trial") or 0)
            cause = causes.pop(trial, "") if trial else ""
            ratings = fms.pop(trial, []) if trial else []
            lap_measures = measures.pop(trial, {}) if trial else {}
            out.append(
                {
                    **r,
                    "crash_cause": cause if r.get("after_crash") else "",
                    "fms_ratings": ratings,
                    "measures": lap_measures,
                }
            )
    return out


def ssq_table(ssq_records: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in ssq_records:
        row = {k: r.get(k) for k in CSV_COLUMNS if not k.startswith("item_")}
        row["lap_time"] = "" if r.get("lap_time") is None else r["lap_time"]
        row["crash_cause"] = r.get("crash_cause", "")
        ratings = r.get("fms_ratings") or []
        row["fms_ratings"] = " ".join(str(v) for v in ratings)
        row["fms_last"] = ratings[-1] if ratings else ""
        row.update({f"item_{i:02d}": v for i, v in enumerate(r["answers"], start=1)})
        lap_measures = r.get("measures") or {}
        row.update({k: "" if lap_measures.get(k) is None else lap_measures[k] for k in MEASURE_COLUMNS})
        row["synthetic"] = "true" if r.get("synthetic") else "false"
        w.writerow(row)
    return buf.getvalue()


def find_sessions(root: Path) -> list[Path]:
    """Every session folder (one with a log) under ``root``, in name order."""
    return sorted(p.parent for p in root.rglob(LOG))
