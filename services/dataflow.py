"""The rig's dataflow: for a deploy profile, who publishes and who reads each key of the topic
registry, on which host (`drivesim graph`). Pure: the registry and a profile in, rows out.

Only put/subscribe keys are shown (every service serves and may ask the status, control and
liveliness keys), and the registry's readers, not the recorder and the Foxglove bridge, which
take every key raw. A key read by a service of the profile that nothing in it publishes is
marked: that input stays silent under this profile (the registry does not say which reads a
core can do without, e.g. the platform's engaged heartbeat, so this is a finding, not a refusal).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivesim.common.topics import TOPICS, Kind
from drivesim.services.deploy_profiles import DeployProfile, ProcessSpec

RAW_READERS = ("recorder", "foxglove")  # read every key raw; named in the registry only where nobody else reads


@dataclass(frozen=True)
class Flow:
    key: str  # the registry's key template
    rate_hz: float | None
    recorded: bool
    publishers: tuple[str, ...]  # "service/instance@host" of the profile's processes
    readers: tuple[str, ...]

    @property
    def unpublished(self) -> bool:
        """Read by a service of the profile, published by none of it."""
        return bool(self.readers) and not self.publishers


def _where(p: ProcessSpec) -> str:
    return f"{p.name}@{p.host}"


def dataflow(profile: DeployProfile) -> list[Flow]:
    """One row per registry key that a process of ``profile`` publishes or reads, registry order."""
    rows = []
    for t in TOPICS:
        if t.kind is not Kind.PUB:
            continue
        everyone = "*" in t.publishers
        pubs = tuple(_where(p) for p in profile.processes if everyone or p.service in t.publishers)
        reads = tuple(
            _where(p) for p in profile.processes if p.service in t.subscribers and p.service not in RAW_READERS
        )
        if pubs or reads:
            rows.append(Flow(t.key, t.rate_hz, t.recorded, pubs, reads))
    return rows


def unpublished_reads(profile: DeployProfile) -> list[str]:
    """One line per key a service of ``profile`` reads that nothing in it publishes."""
    return [f"{f.key}: read by {', '.join(f.readers)}; nothing in the profile publishes it"
            for f in dataflow(profile) if f.unpublished]  # fmt: skip


def render(profile: DeployProfile) -> str:
    rows = dataflow(profile)
    lines = [f"profile {profile.name} ({profile.source}); router on {profile.router_host}"]
    width = max((len(f.key) for f in rows), default=3)
    lines.append(f"{'KEY':<{width}}  {'RATE':>6}  PUBLISHED BY -> READ BY")
    for f in rows:
        rate = f"{f.rate_hz:g} Hz" if f.rate_hz is not None else "event"
        pubs = ", ".join(f.publishers) or "NOTHING IN THIS PROFILE"
        lines.append(f"{f.key:<{width}}  {rate:>6}  {pubs} -> {', '.join(f.readers) or '-'}")
    recorders = [_where(p) for p in profile.processes if p.service == "recorder"]
    if recorders:
        lines.append(f"recorded keys are written by {', '.join(recorders)}")
    lines.extend(f"silent input: {line}" for line in unpublished_reads(profile))
    return "\n".join(lines)
