"""A hostile flood on the bus: malformed and extreme messages on every key a rig reads.

Run beside a rig (``python -m tests.load.flood --rig NAME --router tcp/127.0.0.1:7447
--seconds 60``) or from a test. One process, one Zenoh session, as fast as it can put: random
bytes, truncated and wrong-typed msgpack, and well-typed messages whose every field takes an
extreme value (±1e308, huge and negative ints, empty and huge strings and arrays), on every key
of the registry that a service reads — including made-up cueing instance names. Payloads are
built once, before the flood starts, so the flood runs at the session's own rate.

Loopback only: the router endpoint must be on this machine.

Every put carries the attachment ``FLOOD_MARK``. No service reads attachments, so the flood hits
them in full; the mark is for a test watching the bus beside it (the hot-swap run with the flood),
which must tell the rig's own messages from the flood's when it counts frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import random
import signal
import sys
import threading
import time
import types
import typing
from typing import Any

import msgpack
import zenoh

from drivesim.common.bus import zenoh_config
from drivesim.common.config import ZenohSection, is_loopback
from drivesim.common.messages.base import Struct, encode_reference
from drivesim.common.topics import TOPICS, Kind

FLOOD_MARK = b"drivesim-test-flood"
HUGE_TEXT = "x" * 20_000  # a few payloads are large; most are small, so the rate stays high
FLOATS = (1e308, -1e308, 5e-324, -0.0, 1e12, -1e12, 3.0)
INTS = (2**63 - 1, -(2**63), -1, 0, 2**31)


def extreme_value(tp: Any, rng: random.Random, depth: int = 0, huge: bool = False) -> Any:
    """A well-typed value for annotation ``tp`` at one of its extremes (``huge``: long strings,
    long arrays and big maps too)."""
    if tp is float:
        return rng.choice(FLOATS)
    if tp is int:
        return rng.choice(INTS)
    if tp is bool:
        return rng.random() < 0.5
    if tp is str:
        return rng.choice(("", HUGE_TEXT if huge else "y" * 100, "study", "ghost\x00\xff", "../../x"))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return rng.choice(list(tp))
    if isinstance(tp, type) and issubclass(tp, Struct):
        return extreme_message(tp, rng, depth + 1, huge)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        return tuple(extreme_value(a, rng, depth + 1, huge) for a in args)
    if origin is list:
        if depth > 2 or rng.random() < 0.5:
            return []
        return [extreme_value(args[0], rng, depth + 1)] * (rng.choice((1000, 20_000)) if huge else rng.randrange(1, 8))
    if origin is dict:
        if rng.random() < 0.5:
            return {}
        size = 2000 if huge else rng.randrange(1, 6)
        return {f"k{i}": extreme_value(args[1], rng, depth + 1) for i in range(size)}
    if origin in (typing.Union, types.UnionType):
        inner = next(a for a in args if a is not type(None))
        return None if rng.random() < 0.3 else extreme_value(inner, rng, depth + 1, huge)
    return rng.choice((None, 2**63 - 1, HUGE_TEXT, []))  # JSON value


def extreme_message(cls: type[Struct], rng: random.Random, depth: int = 0, huge: bool = False) -> Struct:
    hints = typing.get_type_hints(cls)
    return cls(**{f.name: extreme_value(hints[f.name], rng, depth, huge) for f in dataclasses.fields(cls)})


def hostile_payloads(cls: type[Struct] | None, rng: random.Random, n: int) -> list[bytes]:
    """``n`` payloads for a key of type ``cls``: half malformed, half well-typed extremes (one in
    twenty of those large)."""
    out: list[bytes] = []
    while len(out) < n:
        kind = rng.randrange(6)
        if kind == 0 or cls is None:
            out.append(rng.randbytes(rng.randrange(0, 64)))
        elif kind == 1:
            good = encode_reference(extreme_message(cls, rng))
            out.append(good[: rng.randrange(0, max(1, len(good)))])  # truncated
        elif kind == 2:
            fields = [f.name for f in dataclasses.fields(cls)]
            out.append(msgpack.packb({f: rng.choice(("x", [1, 2], {"a": None}, True)) for f in fields}))
        else:
            try:
                out.append(encode_reference(extreme_message(cls, rng, huge=rng.random() < 0.05)))
            except (OverflowError, ValueError, TypeError):
                out.append(rng.randbytes(64))
    return out


def flood_keys(rig: str, rng: random.Random) -> list[tuple[str, type[Struct] | None]]:
    """Every key a service reads, with real and made-up instance names."""
    keys: list[tuple[str, type[Struct] | None]] = []
    for t in TOPICS:
        if t.kind is not Kind.PUB:
            continue
        names = {"service": ["platform", "cueing", "physics"], "instance": ["main", "study", "classical"]}
        names["instance"] += [f"junk{rng.randrange(10**6)}" for _ in range(3)]
        if "{instance}" in t.key or "{service}" in t.key:
            for inst in names["instance"]:
                for svc in names["service"] if "{service}" in t.key else [""]:
                    keys.append((f"drivesim/{rig}/" + t.key.format(instance=inst, service=svc), t.msg_type))
        else:
            keys.append((f"drivesim/{rig}/{t.key}", t.msg_type))
    return keys


@dataclasses.dataclass
class FloodResult:
    sent: int
    seconds: float
    keys: int
    errors: int

    @property
    def rate(self) -> float:
        return self.sent / self.seconds if self.seconds else 0.0


def flood(
    rig: str,
    router: str,
    seconds: float,
    *,
    seed: int = 1,
    pool: int = 64,
    stop: threading.Event | None = None,
    certs: str = "",
    identity: str = "viewer",
) -> FloodResult:
    """Flood for ``seconds``, or until ``stop`` is set. With ``certs``: over mutual TLS as
    ``identity`` (a secured rig, whose router refuses the puts that identity may not make)."""
    if not is_loopback(router):
        raise SystemExit(f"{router}: the flood only ever targets this machine (loopback)")
    rng = random.Random(seed)
    keys = flood_keys(rig, rng)
    payloads = {key: hostile_payloads(tp, rng, pool) for key, tp in keys}
    if certs:
        conf = zenoh_config(ZenohSection(router=router, certs=certs), "client", identity=identity)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([router]))
        conf.insert_json5("scouting/multicast/enabled", "false")
    sent = errors = 0
    with zenoh.open(conf) as session:
        pubs = [(session.declare_publisher(key), payloads[key]) for key, _ in keys]
        start = time.monotonic()
        end = start + seconds
        i = 0
        while True:
            pub, pool_of_key = pubs[i % len(pubs)]
            try:
                pub.put(pool_of_key[(i // len(pubs)) % len(pool_of_key)], attachment=FLOOD_MARK)
                sent += 1
            except Exception:  # a refused put counts; the flood goes on
                errors += 1
            i += 1
            if i % 256 == 0 and (time.monotonic() >= end or (stop is not None and stop.is_set())):
                break
        elapsed = time.monotonic() - start
    return FloodResult(sent=sent, seconds=elapsed, keys=len(keys), errors=errors)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", default="default", help="rig name (default: default)")
    p.add_argument("--router", default="tcp/127.0.0.1:7447", help="the rig's router (loopback only)")
    p.add_argument("--seconds", type=float, default=60.0, help="how long to flood (default 60)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--certs", default="", help="a secured rig's certificate folder (drivesim certs init)")
    p.add_argument("--identity", default="viewer", help="with --certs: whose certificate to flood as (default viewer)")
    args = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # stopped early: still say what was sent
    r = flood(args.rig, args.router, args.seconds, seed=args.seed, stop=stop, certs=args.certs, identity=args.identity)
    print(f"flood: {r.sent} messages on {r.keys} keys in {r.seconds:.1f} s ({r.rate:.0f}/s), {r.errors} refused")
    return 0


if __name__ == "__main__":
    sys.exit(main())
