"""Rebuild a recording cut off by a crash (or a full disk) into a valid MCAP.

The damaged file is lexed record by record from the start: every complete record is kept, every
chunk whose data decompresses and passes its CRC is unpacked, and the first truncated record
ends the scan. What was kept is written to a new file with the official writer, which rebuilds
the indexes, statistics and summary. A ``drivesim.recovered`` metadata record says what happened.

Neither touches a ``.part`` a live writer holds (its ``flock``, see :func:`mcapfile.claim_part`):
:func:`recover` (``drivesim recover``) refuses it with :class:`LiveRecording`, and
:func:`recover_leftover`, the same for a ``.part`` found in a recorder's folder at start-up, leaves
it alone. Both hold the lock while they work.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer
from tqdm import tqdm

from drivesim.services.recorder.mcapfile import MCAP_MAGIC, PART_SUFFIX, claim_part

_RECORD_HEAD = struct.Struct("<BQ")
DAMAGED_SUFFIX = ".damaged"  # a recovered leftover that lost more than its cut-off tail, kept
UNRECOVERABLE_SUFFIX = ".unrecoverable"  # a leftover that could not be recovered at all, kept


class RecoverError(Exception):
    """The file cannot be recovered at all (not an MCAP file)."""


class LiveRecording(RecoverError):
    """A live writer holds the file's lock: it is being recorded, not cut off; left untouched."""


@dataclass
class RecoverReport:
    source: Path
    output: Path
    messages: int = 0
    channels: int = 0
    chunks_kept: int = 0
    chunks_skipped: int = 0  # corrupt: bad compression or CRC
    orphan_messages: int = 0  # their channel record was lost
    metadata: int = 0
    attachments: int = 0
    bytes_read: int = 0
    bytes_dropped: int = 0  # the truncated tail
    records_skipped: int = 0  # a record whose body did not parse
    was_complete: bool = False  # the source already had its footer
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "source": str(self.source),
            "output": str(self.output),
            "messages": self.messages,
            "channels": self.channels,
            "chunks_kept": self.chunks_kept,
            "chunks_skipped": self.chunks_skipped,
            "orphan_messages": self.orphan_messages,
            "metadata": self.metadata,
            "attachments": self.attachments,
            "bytes_read": self.bytes_read,
            "bytes_dropped": self.bytes_dropped,
            "records_skipped": self.records_skipped,
            "was_complete": self.was_complete,
            "problems": self.problems,
        }

    @property
    def damaged(self) -> bool:
        """More was lost than the cut-off tail: corrupt chunks, unreadable records, orphans."""
        return bool(self.chunks_skipped or self.records_skipped or self.orphan_messages)


def default_output(source: Path) -> Path:
    """``X.mcap.part`` → ``X.mcap``; anything else → ``X.recovered.mcap``."""
    if source.name.endswith(".mcap" + PART_SUFFIX):
        plain = source.with_name(source.name[: -len(PART_SUFFIX)])
        if not plain.exists():
            return plain
        return plain.with_name(plain.name[: -len(".mcap")] + ".recovered.mcap")
    stem = source.name[: -len(".mcap")] if source.name.endswith(".mcap") else source.name
    return source.with_name(stem + ".recovered.mcap")


def _records(f: io.BufferedReader, size: int, report: RecoverReport, bar: tqdm) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of every complete record after the magic; stops at the first truncated one."""
    pos = len(MCAP_MAGIC)
    while True:
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            report.bytes_dropped += len(head)
            return
        opcode, length = _RECORD_HEAD.unpack(head)
        if length > size - pos - _RECORD_HEAD.size:
            report.bytes_dropped += size - pos
            report.problems.append(f"record 0x{opcode:02x} at byte {pos} is cut off ({length} bytes announced)")
            return
        body = f.read(length)
        pos += _RECORD_HEAD.size + length
        report.bytes_read = pos
        bar.update(_RECORD_HEAD.size + length)
        yield opcode, body


class _Rebuilder:
    """Feeds kept records to a new writer, renumbering schemas and channels as it registers them."""

    def __init__(self, writer: Writer, report: RecoverReport) -> None:
        self.w = writer
        self.report = report
        self.schemas: dict[int, int] = {0: 0}
        self.channels: dict[int, int] = {}

    def record(self, rec: McapRecord) -> None:
        if isinstance(rec, Schema):
            if rec.id not in self.schemas:
                self.schemas[rec.id] = self.w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            if rec.id not in self.channels:
                schema_id = self.schemas.get(rec.schema_id)
                if schema_id is None:
                    self.report.problems.append(f"channel {rec.topic} lost its schema {rec.schema_id}; kept without")
                    schema_id = 0
                self.channels[rec.id] = self.w.register_channel(
                    rec.topic, rec.message_encoding, schema_id, rec.metadata
                )
                self.report.channels += 1
        elif isinstance(rec, Message):
            ch = self.channels.get(rec.channel_id)
            if ch is None:
                self.report.orphan_messages += 1
                return
            self.w.add_message(ch, rec.log_time, rec.data, rec.publish_time, rec.sequence)
            self.report.messages += 1


def lock_holders(path: Path) -> list[int]:
    """Pids holding an ``flock`` on ``path``'s file, from ``/proc/locks`` (best effort: [] if unknown)."""
    try:
        st = os.stat(path)
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return []
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    pids = []
    for line in lines:
        # "1: FLOCK  ADVISORY  WRITE 1234 08:01:5678 0 EOF" (a blocked waiter has "->" after "1:")
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == inode and fields[4].isdigit():
            pids.append(int(fields[4]))
    return sorted(set(pids) - {0})


def recover(source: Path, output: Path | None = None, progress: bool = False) -> RecoverReport:
    """Write a valid MCAP holding every complete record of ``source``; returns what was kept.

    A ``.part`` that a live recorder holds (its ``flock``, see :func:`mcapfile.claim_part`) is
    refused with :class:`LiveRecording`; otherwise the lock is held while recovering, so a recorder
    starting meanwhile leaves the file to this recovery.
    """
    source = Path(source)
    fd, why = claim_part(source)
    if fd is None:
        if why == "live":
            holders = lock_holders(source)
            by = f" (pid {', '.join(map(str, holders))})" if holders else ""
            raise LiveRecording(
                f"{source} is being written by a live recorder{by}: it holds the file's lock. "
                "Nothing was touched. Stop that recorder (it closes the file as NAME.mcap) or recover "
                "only a .part whose recorder is gone."
            )
        if why == "empty":
            raise RecoverError(f"{source} is empty: nothing to recover (a recorder may have just created it)")
        if not source.exists():
            raise RecoverError(f"{source}: no such file")
        # Unlockable for another reason (e.g. a file system without flock): recover without the lock.
    try:
        return _recover(source, output, progress)
    finally:
        if fd is not None:
            os.close(fd)


def _recover(source: Path, output: Path | None, progress: bool) -> RecoverReport:
    """:func:`recover` for a caller that already holds the source's lock (or has none to take)."""
    output = Path(output) if output is not None else default_output(source)
    if output.resolve() == source.resolve():
        raise RecoverError("the output must be a different file from the damaged one")
    report = RecoverReport(source, output)
    size = source.stat().st_size
    tmp = output.with_name(output.name + ".recovering")  # never the source's own .part name
    try:
        _rebuild(source, tmp, size, report, progress)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half-written output left behind
        raise
    os.replace(tmp, output)
    return report


def _rebuild(source: Path, tmp: Path, size: int, report: RecoverReport, progress: bool) -> None:
    with source.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecoverError(f"{source} is not an MCAP file (bad magic)")
        with (
            tmp.open("wb") as out,
            tqdm(total=size, unit="B", unit_scale=True, desc="recover", disable=not progress) as bar,
        ):
            writer: Writer | None = None
            rebuild: _Rebuilder | None = None
            for opcode, body in _records(f, size, report, bar):
                stream = ReadDataStream(io.BytesIO(body))
                try:
                    if opcode == Opcode.HEADER:
                        if writer is None:
                            header = Header.read(stream)
                            writer = Writer(out)
                            writer.start(header.profile, f"{header.library} (recovered by drivesim)".strip())
                            rebuild = _Rebuilder(writer, report)
                        continue
                    if writer is None or rebuild is None:
                        raise RecoverError(f"{source} has no header record")
                    if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                        report.was_complete = True
                        break
                    if opcode == Opcode.CHUNK:
                        try:
                            inner = breakup_chunk(Chunk.read(stream), validate_crc=True)
                        except Exception as exc:  # bad compression, CRC or framing inside the chunk
                            report.chunks_skipped += 1
                            report.problems.append(f"skipped a corrupt chunk: {type(exc).__name__}: {exc}")
                            continue
                        report.chunks_kept += 1
                        for rec in inner:
                            rebuild.record(rec)
                    elif opcode == Opcode.SCHEMA:
                        rebuild.record(Schema.read(stream))
                    elif opcode == Opcode.CHANNEL:
                        rebuild.record(Channel.read(stream))
                    elif opcode == Opcode.MESSAGE:
                        rebuild.record(Message.read(stream, len(body)))
                    elif opcode == Opcode.METADATA:
                        md = Metadata.read(stream)
                        writer.add_metadata(md.name, md.metadata)
                        report.metadata += 1
                    elif opcode == Opcode.ATTACHMENT:
                        att = Attachment.read(stream)
                        writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
                        report.attachments += 1
                    # Indexes, statistics and summary offsets are rebuilt by the writer.
                except RecoverError:
                    raise
                except Exception as exc:  # a record whose body does not parse: keep going past it
                    report.records_skipped += 1
                    report.problems.append(f"skipped an unreadable record 0x{opcode:02x}: {type(exc).__name__}: {exc}")
            if writer is None:
                raise RecoverError(f"{source} has no header record")
            writer.add_metadata(
                "drivesim.recovered",
                {k: v if isinstance(v, str) else repr(v) for k, v in report.as_dict().items() if k != "problems"}
                | {"problems": "; ".join(report.problems[:20])},
            )
            writer.finish()
            out.flush()
            os.fsync(out.fileno())


@dataclass
class Leftover:
    """What became of one ``.part`` file found in a recorder's folder."""

    source: Path
    state: str  # recovered, unrecoverable (set aside), failed (disk trouble), or left alone: live, empty, gone
    report: RecoverReport | None = None
    error: str = ""
    kept_as: Path | None = None  # the source, renamed so it is not taken again, when it was kept

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"source": str(self.source), "state": self.state}
        if self.report is not None:
            r = self.report
            out |= {"output": str(r.output), "messages": r.messages, "channels": r.channels}
            out |= {"bytes_dropped": r.bytes_dropped, "damaged": r.damaged}
        if self.error:
            out["error"] = self.error
        if self.kept_as is not None:
            out["kept_as"] = str(self.kept_as)
        return out


def leftover_parts(folder: Path) -> list[Path]:
    """The ``NAME.mcap.part`` files in a folder, oldest name first (live ones included)."""
    return sorted(p for p in Path(folder).glob("*.mcap" + PART_SUFFIX) if p.is_file())


def recover_leftover(source: Path) -> Leftover:
    """Recover a leftover ``.part`` file unless a live recorder holds it; never raises for a bad one.

    Recovered: ``NAME.mcap`` is written and the ``.part`` removed, or kept as ``.part.damaged``
    when more than the cut-off tail was lost. Not an MCAP file: kept as ``.part.unrecoverable``
    with the error. Either way no later start takes it again. Failed on an I/O error (disk full
    writing the output): left as it is for the next start. Live, empty or gone: left alone.
    """
    source = Path(source)
    fd, why = claim_part(source)
    if fd is None:
        return Leftover(source, why)
    try:
        try:
            report = _recover(source, None, False)  # the lock is held through fd
        except RecoverError as exc:  # the file itself: not MCAP, no header
            kept, aside_error = _set_aside(source, UNRECOVERABLE_SUFFIX)
            return Leftover(
                source, "unrecoverable", error="; ".join(filter(None, [str(exc), aside_error])), kept_as=kept
            )
        except Exception as exc:  # the disk (full, read-only, I/O error): left as it is, for the next start
            return Leftover(source, "failed", error=f"{type(exc).__name__}: {exc}; left as it is")
        if report.damaged:
            kept, aside_error = _set_aside(source, DAMAGED_SUFFIX)
            return Leftover(source, "recovered", report, aside_error, kept)
        try:
            source.unlink()
        except OSError as exc:
            return Leftover(source, "recovered", report, f"cannot remove the source: {exc}", source)
        return Leftover(source, "recovered", report)
    finally:
        os.close(fd)


def _set_aside(source: Path, suffix: str) -> tuple[Path | None, str]:
    """Rename under a name no later start takes again (never over an existing file)."""
    n = 0
    while True:
        target = source.with_name(source.name + suffix + (f"-{n}" if n else ""))
        if not target.exists():
            break
        n += 1
    try:
        os.replace(source, target)
    except OSError as exc:
        return source, f"left as it is, cannot rename it: {exc}"
    return target, ""
