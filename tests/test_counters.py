"""Counters saturate: a status must always encode, whatever a sender's frame ids or sequence
numbers claim (a flood once made a skipped-frame count too big for msgpack, and the service's
status query failed for the rest of its life)."""

from drivesim.common.bus import Counters
from drivesim.common.messages import Lifecycle, Status, decode, encode


def test_a_counter_saturates_and_the_status_still_encodes() -> None:
    c = Counters()
    c.add("frames_skipped", 2**63 - 10)
    c.add("frames_skipped", 2**64)
    c.add("frames_skipped", -5)  # counts never go down
    assert c.get("frames_skipped") == Counters.MAX
    status = Status(service="s", instance="i", version="0", schema_hash="h", lifecycle=Lifecycle.RUNNING, host="h",
                    pid=1, uptime_s=0.0, rates_hz={}, counters=c.snapshot(), last_error="", detail={})  # fmt: skip
    assert decode(Status, encode(status)).counters["frames_skipped"] == Counters.MAX
