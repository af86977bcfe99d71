"""Generated reference material: the key/message table and the JSON Schemas, from the registry.

`drivesim docs --write` refreshes docs/architecture.md (between the markers) and docs/schemas/;
tests/test_docs.py fails when either is out of date, so the docs always match the code.
"""

from __future__ import annotations

import json
from pathlib import Path

from drivesim.common.messages import MESSAGE_TYPES
from drivesim.common.topics import TOPICS, Kind

BEGIN = "<!-- BEGIN GENERATED: topic table (drivesim docs --write) -->"
END = "<!-- END GENERATED: topic table -->"


def topic_table() -> str:
    rows = [
        "| key (under `drivesim/<rig>/`) | kind | message | rate | priority / congestion / express | recorded "
        "| published by | read by | what |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in TOPICS:
        msg = t.msg_type.versioned_name() if t.msg_type else "—"
        if t.kind is Kind.QUERY and t.request_type is not None:
            msg = f"{t.request_type.versioned_name()} → {msg}"
        rate = f"{t.rate_hz:g} Hz" if t.rate_hz else "on change"
        qos = f"{t.qos.priority.value} / {t.qos.congestion.value} / {'yes' if t.qos.express else 'no'}"
        rows.append(
            f"| `{t.key}` | {t.kind.value} | `{msg}` | {rate} | {qos} | {'yes' if t.recorded else 'no'} "
            f"| {', '.join(t.publishers)} | {', '.join(t.subscribers)} | {t.doc} |"
        )
    return "\n".join(rows)


def schemas() -> dict[str, str]:
    """File name → JSON text of every message type's schema."""
    return {
        f"{cls.type_name()}.json": json.dumps(cls.json_schema(), indent=2, sort_keys=True) + "\n"
        for cls in MESSAGE_TYPES
    }


def render_architecture(text: str) -> str:
    """``text`` with the generated block replaced by the current table."""
    if BEGIN not in text or END not in text:
        raise ValueError("docs/architecture.md lost its generated-table markers")
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    return f"{head}{BEGIN}\n{topic_table()}\n{END}{tail}"


def write_docs(docs: Path) -> list[Path]:
    written = []
    arch = docs / "architecture.md"
    new = render_architecture(arch.read_text())
    if new != arch.read_text():
        arch.write_text(new)
        written.append(arch)
    folder = docs / "schemas"
    folder.mkdir(parents=True, exist_ok=True)
    wanted = schemas()
    for stale in folder.glob("*.json"):
        if stale.name not in wanted:
            stale.unlink()
            written.append(stale)
    for name, body in wanted.items():
        path = folder / name
        if not path.exists() or path.read_text() != body:
            path.write_text(body)
            written.append(path)
    return written
