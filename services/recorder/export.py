"""Exports of a recording for other tools.

- ``to_json_mcap``: the same channels with JSON messages and the same JSON Schemas — what
  Foxglove opens (it documents ``json`` + ``jsonschema``, not msgpack). Bytes become base64
  strings, non-finite floats null; a payload that is not msgpack is kept as ``{"raw_base64": ...}``.
- ``to_csv``: one CSV per key, nested fields flattened with dotted names
  (``pose.pitch``, ``motor_targets.0``), times in ns.
"""

from __future__ import annotations

import base64
import csv
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.writer import Writer
from tqdm import tqdm

from drivesim.services.recorder.mcapfile import PART_SUFFIX

RAW_FIELD = "raw_base64"


def jsonable(value: Any) -> Any:
    """A msgpack value as JSON can carry it."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return base64.b64encode(value).decode()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, msgpack.ExtType):
        return {"ext_code": value.code, "data_base64": base64.b64encode(value.data).decode()}
    return value


def decode_payload(channel: Channel, data: bytes) -> Any:
    """The message as a JSON-ready value; undecodable payloads come back as raw base64."""
    try:
        if channel.message_encoding == "msgpack":
            return jsonable(msgpack.unpackb(data, raw=False, strict_map_key=False))
        if channel.message_encoding == "json":
            return json.loads(data)
    except Exception:  # garbage kept by the recorder: show it, do not drop it
        pass
    return {RAW_FIELD: base64.b64encode(data).decode()}


def _messages(path: Path, desc: str, progress: bool) -> Iterator[tuple[Schema | None, Channel, Message]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        total = summary.statistics.message_count if summary and summary.statistics else None
        with tqdm(total=total, unit="msg", desc=desc, disable=not progress) as bar:
            for item in reader.iter_messages(log_time_order=True):
                bar.update(1)
                yield item


def to_json_mcap(source: Path, output: Path, progress: bool = False) -> int:
    """Write ``output`` with every message as JSON; returns the number of messages written."""
    source, output = Path(source), Path(output)
    tmp = output.with_name(output.name + PART_SUFFIX)
    count = 0
    with tmp.open("wb") as out:
        writer = Writer(out)
        writer.start(profile="", library="drivesim export --json")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in _messages(source, "export json", progress):
            ch = channels.get(channel.id)
            if ch is None:
                sid = 0
                if schema is not None and schema.encoding == "jsonschema":
                    sid = schemas.get(schema.id) or writer.register_schema(schema.name, "jsonschema", schema.data)
                    schemas[schema.id] = sid
                meta = {**channel.metadata, "drivesim.exported_from": str(source)}
                ch = channels[channel.id] = writer.register_channel(channel.topic, "json", sid, meta)
            body = json.dumps(decode_payload(channel, message.data), separators=(",", ":")).encode()
            writer.add_message(ch, message.log_time, body, message.publish_time, message.sequence)
            count += 1
        with source.open("rb") as f:
            reader = make_reader(f)
            for md in reader.iter_metadata():
                writer.add_metadata(md.name, dict(md.metadata))
            for att in reader.iter_attachments():
                writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        writer.finish()
    tmp.replace(output)
    return count


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested maps and sequences to one level with dotted names."""
    if isinstance(value, dict):
        if not value and prefix:
            return {prefix: ""}
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list):
        if not value:
            return {prefix: ""}
        out = {}
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}.{i}" if prefix else str(i)))
        return out
    return {prefix or "value": "" if value is None else value}


def csv_name(key: str) -> str:
    """``drivesim/lab/cueing/study/command`` → ``cueing.study.command.csv``."""
    parts = key.split("/")
    if len(parts) > 2 and parts[0] == "drivesim":
        parts = parts[2:]
    return ".".join(p.replace(".", "_") for p in parts if p) + ".csv"


def to_csv(source: Path, folder: Path, progress: bool = False) -> dict[str, Path]:
    """One CSV per key; returns key → file. Two passes: the columns are the union over messages."""
    source, folder = Path(source), Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    columns: dict[str, dict[str, None]] = {}  # ordered sets
    for _schema, channel, message in _messages(source, "export csv (columns)", progress):
        cols = columns.setdefault(channel.topic, {})
        for name in flatten(decode_payload(channel, message.data)):
            cols.setdefault(name, None)
    files = {key: folder / csv_name(key) for key in columns}
    handles = {key: path.open("w", newline="") for key, path in files.items()}
    try:
        writers = {}
        for key, fh in handles.items():
            w = csv.DictWriter(fh, ["log_time_ns", "publish_time_ns", "sequence", *columns[key]])
            w.writeheader()
            writers[key] = w
        for _schema, channel, message in _messages(source, "export csv (rows)", progress):
            row = flatten(decode_payload(channel, message.data))
            row.update(log_time_ns=message.log_time, publish_time_ns=message.publish_time, sequence=message.sequence)
            writers[channel.topic].writerow(row)
    finally:
        for fh in handles.values():
            fh.close()
    return files
