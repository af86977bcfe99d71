"""The ACL generated from the topic registry, the TLS config, and `drivesim certs` init/check."""

from __future__ import annotations

import datetime
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import zenoh

from drivesim.common.bus import zenoh_config
from drivesim.common.config import ZenohSection
from drivesim.common.security import (
    DECLARE_QUERYABLE,
    DECLARE_SUBSCRIBER,
    LIVELINESS_TOKEN,
    OPERATOR,
    PUT,
    QUERY,
    grants,
    key_includes,
    rig_identities,
    zenoh_acl,
)
from drivesim.common.topics import TOPICS, Kind, Topic, topic
from drivesim.services import certs
from drivesim.services.registry import SERVICES

RIG = "lab"
G = grants(RIG, SERVICES)
IDS = rig_identities(SERVICES)


def k(rel: str) -> str:
    return f"drivesim/{RIG}/{rel}"


def test_identities_are_every_service_the_registry_names_router_and_operator() -> None:
    assert set(SERVICES) <= set(IDS)
    assert {"router", "operator", "viewer"} <= set(IDS)


def test_only_cueing_may_put_platform_commands() -> None:
    for identity in IDS:
        allowed = G.permits(identity, "ingress", PUT, k("cueing/study/command"))
        assert allowed is (identity == "cueing"), identity
    assert not G.permits("stranger", "ingress", PUT, k("cueing/study/command"))


@pytest.mark.parametrize(
    "t", [t for t in TOPICS if t.kind is Kind.PUB and "*" not in t.publishers], ids=lambda t: t.name
)
def test_every_published_key_is_put_only_by_its_registered_publishers(t: Topic) -> None:
    key = t.key_for(RIG, **{p: "main" for p in t.placeholders})
    for identity in IDS:
        assert G.permits(identity, "ingress", PUT, key) is (identity in t.publishers), (identity, key)


def test_control_only_by_experiment_operator_and_viewer_status_by_everyone() -> None:
    askers = set(topic("control").subscribers)
    assert askers == {"experiment", "operator", "viewer"}  # the viewer for its operator page
    for identity in IDS:
        for service in ("platform", "physics"):
            assert G.permits(identity, "ingress", QUERY, k(f"control/{service}/main")) is (identity in askers)
            assert G.permits(identity, "ingress", QUERY, k(f"status/{service}/main"))


def test_each_identity_serves_and_announces_only_under_its_own_name() -> None:
    assert G.permits("platform", "ingress", DECLARE_QUERYABLE, k("control/platform/main"))
    assert not G.permits("input", "ingress", DECLARE_QUERYABLE, k("control/platform/main"))
    assert G.permits("input", "ingress", LIVELINESS_TOKEN, k("alive/input/main"))
    assert not G.permits("input", "ingress", LIVELINESS_TOKEN, k("alive/cueing/study"))  # no fake failover
    assert G.permits("physics", "ingress", PUT, k("params/physics/main"))
    assert not G.permits("physics", "ingress", PUT, k("params/platform/main"))


def test_everyone_authenticated_reads_everything_of_the_rig_and_nothing_else() -> None:
    for identity in IDS:
        assert G.permits(identity, "ingress", DECLARE_SUBSCRIBER, k("platform/state"))
        assert G.permits(identity, "ingress", DECLARE_SUBSCRIBER, k("**"))
    assert not G.permits(OPERATOR, "ingress", DECLARE_SUBSCRIBER, "drivesim/otherrig/platform/state")
    assert not G.permits(OPERATOR, "ingress", PUT, "drivesim/otherrig/cueing/study/command")


def test_zenoh_acl_is_deny_by_default_and_zenoh_accepts_it() -> None:
    acl = zenoh_acl(G)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids and set(policy["subjects"]) <= subject_ids
    command_rules = [r for r in acl["rules"] if r["key_exprs"] == [k("cueing/*/command")] and "put" in r["messages"]]
    assert len(command_rules) == 1
    policy = next(p for p in acl["policies"] if p["rules"] == [command_rules[0]["id"]])
    subject = next(s for s in acl["subjects"] if s["id"] == policy["subjects"][0])
    assert subject["cert_common_names"] == ["cueing"]
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(acl))  # Zenoh's parser is strict: typos fail here


def test_key_includes() -> None:
    assert key_includes("a/*/c", "a/b/c") and not key_includes("a/*/c", "a/b/x/c")
    assert key_includes("a/**", "a/b/c") and key_includes("a/**", "a") and not key_includes("a/**", "b/a")


def test_secure_config_is_mutual_tls_and_peers_become_clients(tmp_path: Path) -> None:
    z = ZenohSection(router="tls/10.9.0.1:7447", certs=str(tmp_path))
    conf = zenoh_config(z, "peer", identity="platform")
    assert json.loads(conf.get_json("mode")) == "client"
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True  # on the connecting side too (the gotcha)
    assert tls["connect_certificate"] == f"{tmp_path}/platform.pem"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    with pytest.raises(ValueError, match="access-control"):
        zenoh_config(z, "router", identity="router")


# ---------------------------------------------------------------- certs


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    certs.init(folder, IDS, [*certs.rig_addresses(None), "10.9.0.1"])
    return folder


def problems(folder: Path, identities: list[str], router_address: str = "") -> dict[str, str]:
    return {f.identity: f.text for f in certs.check(folder, identities, router_address) if not f.ok}


def test_init_makes_a_ca_and_a_valid_certificate_per_identity(made: Path) -> None:
    assert problems(made, IDS, "10.9.0.1") == {}
    assert (made / "platform.key").stat().st_mode & 0o077 == 0


def test_check_names_a_missing_identity(made: Path, tmp_path: Path) -> None:
    folder = tmp_path / "c"
    shutil.copytree(made, folder)
    (folder / "platform.key").unlink()
    assert "missing identity" in problems(folder, ["platform", "cueing"])["platform"]


def test_check_finds_a_key_mismatch_and_a_wrong_ca(made: Path, tmp_path: Path) -> None:
    folder = tmp_path / "c"
    shutil.copytree(made, folder)
    shutil.copy(folder / "cueing.key", folder / "platform.key")
    other = tmp_path / "other"
    certs.init(other, ["input"], ["localhost"])
    for ext in ("pem", "key"):
        shutil.copy(other / f"input.{ext}", folder / f"input.{ext}")
    found = problems(folder, ["platform", "input", "cueing"])
    assert "key mismatch" in found["platform"]
    assert "wrong CA" in found["input"]
    assert "cueing" not in found


def test_check_finds_an_expired_certificate_and_a_router_that_does_not_name_its_address(
    made: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "c"
    shutil.copytree(made, folder)
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    ca_key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    long_ago = datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=30)
    certs.issue(folder, "physics", ca_key, ca, ["localhost"], days=2, not_before=long_ago)
    found = problems(folder, ["physics", "router"], router_address="10.9.0.77")
    assert "expired on" in found["physics"]
    assert "does not name 10.9.0.77" in found["router"]


# ---------------------------------------------------------------- what each certificate may do


def _eku(folder: Path, identity: str) -> set[str]:
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((folder / f"{identity}.pem").read_bytes())
    names = {x509.oid.ExtendedKeyUsageOID.SERVER_AUTH: "server", x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH: "client"}
    return {names[oid] for oid in cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value}


def _san(folder: Path, identity: str) -> list[str]:
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((folder / f"{identity}.pem").read_bytes())
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [str(v) for v in san.get_values_for_type(x509.IPAddress)] + san.get_values_for_type(x509.DNSName)


def test_only_the_router_and_the_viewer_may_serve(made: Path) -> None:
    assert _eku(made, "router") == {"server"}  # it only listens
    assert _eku(made, "viewer") == {"server", "client"}  # HTTPS pages, and a client of the router
    for identity in set(IDS) - {"router", "viewer"}:
        assert _eku(made, identity) == {"client"}, identity
        assert _san(made, identity) == [], identity  # a client is known by its CN, it names no host
    assert "10.9.0.1" in _san(made, "router") and "10.9.0.1" in _san(made, "viewer")


def _issue_with(folder: Path, identity: str, usage: tuple[str, ...]) -> None:
    """A certificate for ``identity`` with the given extended key usage, naming loopback (as a
    server must), signed by the folder's CA: what a careless or older issuer would make."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    oid = {"server": x509.oid.ExtendedKeyUsageOID.SERVER_AUTH, "client": x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH}
    ca_key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    name = x509.Name([x509.NameAttribute(x509.oid.NameOID.COMMON_NAME, identity)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([oid[u] for u in usage]), critical=False)
        .add_extension(certs._san(certs.rig_addresses(None)), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    (folder / f"{identity}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (folder / f"{identity}.key").write_bytes(certs._key_pem(key))


def test_check_refuses_a_service_certificate_that_may_serve_and_a_router_one_that_may_not(
    made: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "c"
    shutil.copytree(made, folder)
    _issue_with(folder, "platform", ("server", "client"))  # as every certificate was before
    _issue_with(folder, "router", ("client",))
    found: dict[str, str] = {}
    for f in certs.check(folder, ["platform", "router", "cueing"]):
        if not f.ok:
            found[f.identity] = found.get(f.identity, "") + f.text + "\n"
    assert "also allows serverAuth" in found["platform"]
    assert "lacks serverAuth" in found["router"] and "also allows clientAuth" in found["router"]
    assert "cueing" not in found


def test_the_box_gets_no_operator_key() -> None:
    from drivesim.common.config import parse_rig

    rig = parse_rig(
        '[rig]\nname = "lab"\nprofile = "two-host"\n[hosts]\npc = "10.9.0.1"\nbox = "10.9.0.2"\n'
        '[zenoh]\nrouter = "tls/10.9.0.1:7447"\ncerts = "/etc/drivesim/certs"\n',
        "rig.toml",
    )
    assert certs.host_identities(rig, "box") == ["emulator", "platform"]
    pc = certs.host_identities(rig, "pc")
    assert OPERATOR in pc and "router" in pc and "platform" not in pc


def test_cli_lists_no_operator_files_for_the_box(made: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    rig = tmp_path / "rig.toml"
    rig.write_text(
        '[rig]\nname = "lab"\nprofile = "two-host"\n[hosts]\npc = "10.9.0.1"\nbox = "10.9.0.2"\n'
        '[zenoh]\nrouter = "tls/10.9.0.1:7447"\ncerts = "certs"\n'
    )
    done = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "certs", "init", str(tmp_path / "ca"), "--config", str(rig)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    box = next(line for line in done.stdout.splitlines() if line.startswith("  box:")).split()[1:]
    assert sorted(box) == ["ca.pem", "emulator.key", "emulator.pem", "platform.key", "platform.pem"]
    pc = next(line for line in done.stdout.splitlines() if line.startswith("  pc:")).split()[1:]
    assert "operator.key" in pc and "router.key" in pc


def _router(folder: Path, tmp_path: Path) -> tuple[str, Any]:
    import subprocess
    import sys

    from drivesim.services.launcher import wait_for_tcp
    from tests.conftest import child_env, free_port

    endpoint = f"tls/127.0.0.1:{free_port()}"
    rig = tmp_path / f"rig-{folder.name}.toml"
    rig.write_text(f'[rig]\nname = "lab"\n[zenoh]\nrouter = "{endpoint}"\ncerts = "{folder}"\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivesim.services.cli", "router", "--config", str(rig)], env=child_env()
    )
    if not wait_for_tcp(endpoint, 15.0):
        proc.terminate()
        pytest.fail("the router did not start")
    return endpoint, proc


def _joins(folder: Path, endpoint: str, identity: str) -> bool:
    """Can a client session with ``identity``'s certificate from ``folder`` link to the router?
    (A refused link makes open() give up at the client's 5 s connect timeout.)"""
    z = ZenohSection(router=endpoint, certs=str(folder))
    try:
        session = zenoh.open(zenoh_config(z, "client", identity=identity))
    except zenoh.ZError:
        return False
    try:
        return len(list(session.info.routers_zid())) == 1
    finally:
        session.close()


@pytest.mark.timeout(120)
def test_zenoh_tls_enforces_what_each_certificate_may_do(made: Path, tmp_path: Path) -> None:
    """Zenoh's TLS (rustls, webpki) checks the extended key usage on both ends: a certificate
    without serverAuth cannot be the router, one without clientAuth cannot join it."""
    good = tmp_path / "good"
    shutil.copytree(made, good)
    _issue_with(good, "cueing", ("server",))  # a client certificate that may only serve
    client_only_router = tmp_path / "client-only-router"
    shutil.copytree(made, client_only_router)
    _issue_with(client_only_router, "router", ("client",))  # names loopback: only its usage is wrong
    endpoint, proc = _router(good, tmp_path)
    try:
        assert _joins(good, endpoint, "platform")  # clientAuth: joins
        assert not _joins(good, endpoint, "cueing")  # serverAuth only: the router refuses it
    finally:
        proc.terminate()
        proc.wait(10)
    endpoint, proc = _router(client_only_router, tmp_path)
    try:
        assert not _joins(client_only_router, endpoint, "platform")  # the client refuses that router
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_on_a_secured_rig_the_recorder_still_records_the_services_parameters(made: Path, tmp_path: Path) -> None:
    """A secured rig on loopback TLS (router with the generated ACL, physics and the recorder as
    their own identities): the recorder may not ask ``control`` (params.get), so it takes each
    service's parameters from ``status?params``, which everyone may ask. Before, its files on a
    secured rig had no parameters at all."""
    import subprocess
    import sys

    from drivesim.common.bus import Bus
    from drivesim.common.config import load_rig
    from drivesim.common.messages import ControlRequest
    from drivesim.common.recording import open_recording
    from drivesim.common.runtime import wait_until
    from tests.conftest import child_env

    _endpoint, router = _router(made, tmp_path)
    rig = tmp_path / f"rig-{made.name}.toml"
    out = tmp_path / "runs"
    procs = [router]
    try:
        for args in (("physics", "--set", "rate_hz=250"), ("recorder", "--set", f"output_dir={out}")):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "drivesim.services.cli", "run", *args, "--config", str(rig)], env=child_env()
            ))  # fmt: skip
        cfg = load_rig(rig)
        with Bus.open(cfg, "client", identity="operator") as bus:

            def recording() -> bool:
                res = bus.query("status", service="recorder", instance="main", timeout_s=1.0).replies
                return bool(res) and bool(res[0][1].detail.get("recording"))

            physics_up = lambda: bool(bus.query("status", service="physics", instance="main", timeout_s=1.0).replies)  # noqa: E731
            assert wait_until(physics_up, 30.0) and wait_until(recording, 30.0)
            asked = bus.query("status", parameters="params", service="physics", instance="main").replies[0][1]
            plain = bus.query("status", service="physics", instance="main").replies[0][1]
            assert asked.detail["params"]["rate_hz"] == 250.0 and "params" not in plain.detail  # only when asked
            res = bus.query("control", ControlRequest(op="split", origin="test"), service="recorder", instance="main")
            assert res.replies and res.replies[0][1].ok, res  # a new file, with physics surely up at its start

            def contexts() -> int:
                res = bus.query("status", service="recorder", instance="main", timeout_s=1.0).replies
                return int(res[0][1].counters.get("file_contexts_written", 0)) if res else 0

            assert wait_until(lambda: contexts() >= 2, 10.0), "the new file's context never came"
            stop = bus.query("control", ControlRequest(op="stop", origin="test"), service="recorder", instance="main")
            assert stop.replies and stop.replies[0][1].ok, stop
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(10)
    files = sorted(out.rglob("*.mcap"))
    with open_recording(files[-1]) as reader:
        params = reader.metadata.get("drivesim.params", {})
        assert params, (files, reader.metadata.keys())
        attached = [a.name for a in reader.attachments()]
    assert json.loads(params["physics/main"])["rate_hz"] == 250.0, params.keys()
    assert any(name.startswith("track-main-") for name in attached), attached  # the track physics drives
