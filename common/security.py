"""Security of a rig that leaves loopback: mutual TLS on every link and an access-control list
generated from the topic registry.

Identities are certificate common names: one per service (the CN is the service name, e.g.
``platform``), plus ``router`` for the rig's router and ``operator`` for people and their tools
(``drivesim status``, ``drivesim platform arm``, the experiment console, tests).

The ACL is enforced by the router. With security on, every service joins as a client of the
router (a star), so every sample passes one node that knows who sent it; peer links between
services would bypass it. Deny by default; what is allowed, on ``drivesim/<rig>/...``:

- **put** on a published key: only its registered publishers (``cueing/*/command`` only by
  ``cueing``). Keys with a ``{service}`` placeholder and ``*`` publishers (``params/...``) are
  put by each identity under its own name only.
- **subscribe** (and liveliness subscribe/query): every authenticated identity may read every
  state key; readings move nothing.
- **queryables**: each identity serves ``status/``, ``control/`` and ``alive/`` under its own
  name only; ``status`` may be queried by everyone authenticated, ``control`` only by the
  topic's registered readers (``experiment``, ``operator``, and ``viewer`` for its operator page,
  whose every action needs the operator token).
- **egress** from the router: everything under the rig prefix (what reaches the router has
  already passed the ingress rules above).

``grants`` is the model, ``zenoh_acl`` turns it into Zenoh's ``access_control`` block, and
``Grants.permits`` answers "may X do Y on key K" for tests and ``drivesim certs check``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from drivesim.common.topics import ROOT, TOPICS, Kind, Topic

ROUTER = "router"
OPERATOR = "operator"
VIEWER = "viewer"
SERVER, CLIENT = "server", "client"

# Which end of a TLS link each identity's certificate may be (its extended key usage). Only the
# router listens for Zenoh links (on a secured rig every service is its client) and only the
# viewer serves HTTPS (its pages beyond loopback) besides joining the router; every other
# certificate may only connect, so a service's key taken from its host cannot pose as the router.
_USAGE = {ROUTER: (SERVER,), VIEWER: (SERVER, CLIENT)}


def certificate_usage(identity: str) -> tuple[str, ...]:
    """``server`` and/or ``client``: what ``identity``'s certificate is issued for."""
    return _USAGE.get(identity, (CLIENT,))


ANYONE = "*"  # any authenticated identity (a certificate signed by the rig's CA)

# Zenoh ACL message kinds (zenoh 1.10).
PUT, DELETE = "put", "delete"
DECLARE_SUBSCRIBER, QUERY, REPLY, DECLARE_QUERYABLE = "declare_subscriber", "query", "reply", "declare_queryable"
LIVELINESS_TOKEN, LIVELINESS_QUERY, LIVELINESS_SUBSCRIBER = (
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
ALL_MESSAGES = (
    PUT,
    DELETE,
    DECLARE_SUBSCRIBER,
    QUERY,
    REPLY,
    DECLARE_QUERYABLE,
    LIVELINESS_TOKEN,
    LIVELINESS_QUERY,
    LIVELINESS_SUBSCRIBER,
)


def rig_identities(service_names: Iterable[str]) -> list[str]:
    """Every identity a rig's certificates are made for: services, topic readers, router, operator."""
    names = set(service_names) | {ROUTER, OPERATOR}
    for t in TOPICS:
        names.update(n for n in (*t.publishers, *t.subscribers) if n != ANYONE)
    return sorted(names)


@dataclass(frozen=True)
class Grant:
    """One allowed (identity, flow, message kinds, key expression)."""

    identity: str  # a CN, or ANYONE
    flow: str  # "ingress" (into the router from that identity) or "egress" (to it)
    messages: tuple[str, ...]
    key_expr: str
    why: str  # which registry entry this comes from


def _key(rig: str, t: Topic, service: str | None = None) -> str:
    values = {p: "*" for p in t.placeholders}
    if service is not None and "service" in values:
        values["service"] = service
    return f"{ROOT}/{rig}/" + t.key.format(**values)


@dataclass(frozen=True)
class Grants:
    rig: str
    identities: tuple[str, ...]
    items: tuple[Grant, ...]

    def permits(self, identity: str, flow: str, message: str, key: str) -> bool:
        """Would the router let ``identity`` do ``message`` on the concrete ``key``?"""
        for g in self.items:
            if g.flow != flow or message not in g.messages:
                continue
            if g.identity not in (identity, ANYONE):
                continue
            if identity not in self.identities and g.identity != ANYONE:
                continue
            if key_includes(g.key_expr, key):
                return True
        return False


def grants(rig: str, identities: Iterable[str]) -> Grants:
    """The rig's access rules, from the topic registry."""
    ids = tuple(rig_identities(identities))
    out: list[Grant] = []
    for t in TOPICS:
        own = "service" in t.placeholders and ANYONE in t.publishers
        if t.kind is Kind.PUB:
            if own:
                out += [Grant(i, "ingress", (PUT, DELETE), _key(rig, t, i), f"{t.name}: own key") for i in ids]
            else:
                out += [Grant(p, "ingress", (PUT, DELETE), _key(rig, t), f"{t.name}: publisher") for p in t.publishers]
        elif t.kind is Kind.QUERY:
            servers = ids if own else t.publishers
            out += [
                Grant(s, "ingress", (DECLARE_QUERYABLE, REPLY), _key(rig, t, s if own else None), f"{t.name}: serves")
                for s in servers
            ]
            askers = [ANYONE] if ANYONE in t.subscribers else list(t.subscribers)
            out += [Grant(a, "ingress", (QUERY,), _key(rig, t), f"{t.name}: may ask") for a in askers]
        elif t.kind is Kind.LIVELINESS:
            servers = ids if own else t.publishers
            out += [Grant(s, "ingress", (LIVELINESS_TOKEN,), _key(rig, t, s), f"{t.name}: own token") for s in servers]
            out.append(
                Grant(ANYONE, "ingress", (LIVELINESS_QUERY, LIVELINESS_SUBSCRIBER), _key(rig, t), f"{t.name}: watch")
            )
    # Reading moves nothing: every authenticated identity may subscribe to anything of the rig
    # (the recorder takes the whole prefix, unknown keys included).
    out.append(Grant(ANYONE, "ingress", (DECLARE_SUBSCRIBER,), f"{ROOT}/{rig}/**", "read by all"))
    out.append(Grant(ANYONE, "egress", ALL_MESSAGES, f"{ROOT}/{rig}/**", "delivery of what passed ingress"))
    return Grants(rig, ids, tuple(out))


def zenoh_acl(g: Grants) -> dict[str, Any]:
    """Zenoh's ``access_control`` block for the router: deny by default, one rule per grant."""
    subjects = [{"id": f"id_{i}", "cert_common_names": [i]} for i in g.identities]
    # Any authenticated identity: every link is mutual TLS with a certificate of the rig's CA.
    subjects.append({"id": "authenticated", "link_protocols": ["tls"]})
    rules, policies = [], []
    for n, grant in enumerate(g.items):
        rule_id = f"r{n}_{re.sub(r'[^A-Za-z0-9_]', '_', grant.why)}"
        rules.append(
            {
                "id": rule_id,
                "permission": "allow",
                "flows": [grant.flow],
                "messages": list(grant.messages),
                "key_exprs": [grant.key_expr],
            }
        )
        subject = "authenticated" if grant.identity == ANYONE else f"id_{grant.identity}"
        policies.append({"rules": [rule_id], "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def key_includes(pattern: str, key: str) -> bool:
    """Does key expression ``pattern`` include ``key`` (``*`` one chunk, ``**`` any number)?"""
    p, k = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j]) and match(i + 1, j + 1)

    return match(0, 0)


def cert_paths(certs_dir: str, identity: str) -> tuple[str, str]:
    """(certificate, private key) of one identity in a folder made by ``drivesim certs init``."""
    return f"{certs_dir}/{identity}.pem", f"{certs_dir}/{identity}.key"


def tls_config(certs_dir: str, role: str, identity: str) -> dict[str, Any]:
    """Zenoh's ``transport/link/tls`` block: mutual TLS with the rig's CA, on both sides."""
    cert, key = cert_paths(certs_dir, identity)
    # enable_mtls on the connecting side too: without it the client sends no certificate.
    block: dict[str, Any] = {"root_ca_certificate": f"{certs_dir}/ca.pem", "enable_mtls": True}
    if role == "router":
        block.update(listen_certificate=cert, listen_private_key=key)
    else:
        block.update(connect_certificate=cert, connect_private_key=key)
    return block
