"""What the recorder tells the rig: files started, split and closed, and write faults."""

from __future__ import annotations

import enum

from drivesim.common.messages.base import Message, doc, message_type


class RecorderEventKind(enum.Enum):
    STARTED = "started"  # a recording file was opened
    SPLIT = "split"  # the file was closed and the next one opened (size, time or an explicit split)
    STOPPED = "stopped"  # recording stopped and the file was closed cleanly
    FAULT = "fault"  # writing failed (disk full, unwritable): recording stopped, the file kept readable


@message_type
class RecorderEvent(Message):
    """A recording file's life: opened, split, closed, or stopped by a write fault."""

    kind: RecorderEventKind = doc("started, split, stopped or fault")
    path: str = doc("the recording file concerned (the final name, without the .part suffix)")
    session_id: str = doc("session id given to 'start', '' if none")
    participant_id: str = doc("participant id given to 'start', '' if none")
    reason: str = doc("why: the operator's request, rotation by size or time, or the write error", default="")
    messages: int = doc("messages written to that file so far", default=0)
    size_bytes: int = doc("bytes written to that file so far", default=0)
    lost: int = doc("messages missing from sequence gaps in that file so far", default=0)
