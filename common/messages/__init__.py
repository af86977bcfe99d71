"""Every message type drivesim puts on the bus, defined once.

Import the types from here: ``from drivesim.common.messages import VehicleState``.
"""

from __future__ import annotations

import functools
import hashlib

from drivesim.common.messages.base import (
    MSGPACK_ENCODING,
    DecodeError,
    JsonValue,
    Message,
    Struct,
    decode,
    encode,
    wire_encoding,
)
from drivesim.common.messages.experiment import ExperimentPhaseKind, ExperimentState, SsqRecord
from drivesim.common.messages.platform import (
    EngagedHeartbeat,
    PlatformCommand,
    PlatformEvent,
    PlatformMode,
    PlatformState,
    Pose,
)
from drivesim.common.messages.recorder import RecorderEvent, RecorderEventKind
from drivesim.common.messages.system import (
    ControlReply,
    ControlRequest,
    Lifecycle,
    ParamChange,
    Status,
)
from drivesim.common.messages.telemetry import RawPacket, TelemetryPackets
from drivesim.common.messages.vehicle import (
    Controls,
    GearSelector,
    PhysicsEvent,
    PhysicsEventKind,
    VehicleState,
    WheelFeedback,
)
from drivesim.common.messages.viewer import OperatorAction, XrFrames

# The message types that travel as top-level payloads; their schemas are snapshotted.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    Status,
    ParamChange,
    ControlRequest,
    ControlReply,
    Controls,
    WheelFeedback,
    VehicleState,
    PhysicsEvent,
    PlatformCommand,
    PlatformState,
    PlatformEvent,
    EngagedHeartbeat,
    RecorderEvent,
    ExperimentState,
    SsqRecord,
    OperatorAction,
    TelemetryPackets,
    XrFrames,
)


@functools.cache  # the types are fixed at import; every status answer carries it
def build_schema_hash() -> str:
    """One hash over every message schema: two builds that agree on it speak the same wire format."""
    h = hashlib.sha256()
    for cls in sorted(MESSAGE_TYPES, key=lambda c: c.versioned_name()):
        h.update(cls.versioned_name().encode())
        h.update(cls.type_schema_hash().encode())
    return h.hexdigest()[:16]


__all__ = [
    "MESSAGE_TYPES",
    "MSGPACK_ENCODING",
    "ControlReply",
    "ControlRequest",
    "Controls",
    "DecodeError",
    "EngagedHeartbeat",
    "ExperimentPhaseKind",
    "ExperimentState",
    "GearSelector",
    "JsonValue",
    "Lifecycle",
    "Message",
    "OperatorAction",
    "ParamChange",
    "PhysicsEvent",
    "PhysicsEventKind",
    "PlatformCommand",
    "PlatformEvent",
    "PlatformMode",
    "PlatformState",
    "Pose",
    "RawPacket",
    "RecorderEvent",
    "RecorderEventKind",
    "SsqRecord",
    "Status",
    "Struct",
    "TelemetryPackets",
    "VehicleState",
    "WheelFeedback",
    "XrFrames",
    "build_schema_hash",
    "decode",
    "encode",
    "wire_encoding",
]
