"""Raw datagrams of a telemetry source, recorded so a session can be re-run through a newer parser."""

from __future__ import annotations

from drivesim.common.messages.base import Message, Struct, doc, message_type


@message_type
class RawPacket(Struct):
    """One datagram as it arrived, before any parsing."""

    arrival_ns: int = doc("arrival time on the source service's monotonic clock, ns")
    sender: str = doc("sender address and port, 'HOST:PORT'")
    data_b64: str = doc("the datagram's bytes, base64 (RFC 4648)")


@message_type
class TelemetryPackets(Message):
    """The datagrams a telemetry source accepted from allowed senders since its previous step, in
    arrival order (malformed ones included: a newer parser may read them)."""

    source: str = doc("format name: beamng, lfs or json")
    packets: list[RawPacket] = doc("datagrams in arrival order", default_factory=list)
