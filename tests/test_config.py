"""Rig files: defaults, validation, and errors that name the line and the key."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivesim.common.config import DEFAULT_ROUTER, ConfigError, Params, load_rig, locate_key, param, parse_rig


@dataclass
class DemoParams(Params):
    rate_hz: float = param(90.0, "frame rate", unit="Hz", min=30, max=1000, live=False)
    lane: int = param(0, "lane", min=0, max=3)
    mode: str = param("study", "algorithm", choices=("study", "classical"))
    gains: list[float] = param([1.0, 2.0], "gains")

    def check(self) -> None:
        if self.mode == "classical" and self.lane == 3:
            raise ConfigError("classical cannot drive lane 3 (a cross-field rule)", "lane")


def test_defaults_are_the_embedded_single_machine_setup() -> None:
    cfg = load_rig(None)
    assert cfg.rig == "default" and cfg.profile == "embedded"
    assert cfg.zenoh.router == DEFAULT_ROUTER == "tcp/127.0.0.1:7447"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:0"]  # loopback only


RIG = """\
[rig]
name = "lab2"

[zenoh]
router = "tls/192.168.10.2:7447"
certs = "/etc/drivesim/certs"

[services.demo]
lane = 2
rate_hz = 5000
"""


def test_service_table_errors_name_file_line_and_key() -> None:
    cfg = parse_rig(RIG, "lab.toml")
    assert cfg.rig == "lab2" and cfg.zenoh.secure
    with pytest.raises(ConfigError) as err:
        DemoParams.from_mapping(cfg.service_table("demo"), where="services.demo")
    located = cfg.error(err.value)
    assert str(located) == "lab.toml:10: services.demo.rate_hz: 5000.0 is above the maximum 1000"


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        ('[zenoh]\nmode = "router"\n', 2, "zenoh.mode: must be 'peer' or 'client'"),
        ('[zenoh]\nrouter = "localhost"\n', 2, "not a Zenoh endpoint"),
        ('\n[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\nlease_ms = 5\n', 4, "zenoh.lease_ms"),
        ('[rig]\nname = "a/b"\n', 2, "rig.name"),
        ("[zenoh]\nrouterr = 1\n", 2, "unknown key"),
        ("\n\nbogus = 1\n", 3, "bogus: unknown key"),
        ("[zenoh\n", 1, "not valid TOML"),
        ('[zenoh]\nrouter = "tcp/10.1.0.1:7447"\n', 2, "plain links beyond loopback are refused"),
        ('[zenoh]\n\nlisten = ["tcp/0.0.0.0:0"]\n', 3, "zenoh.listen: 'tcp/0.0.0.0:0' leaves loopback"),
        ('[zenoh]\nrouter = "tls/10.1.0.1:7447"\n', 2, "needs [zenoh] certs"),
        ('[zenoh]\ncerts = "c"\n', 1, "every link is tls/"),
        ('[hosts]\npc = "10.1.0.1"\nbox = "no such"\n', 3, "hosts.box: 'no such' is not an IP address"),
    ],
)
def test_rig_file_errors(text: str, line: int, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_rig(text, "r.toml")
    assert err.value.line == line
    assert words in str(err.value)
    assert str(err.value).startswith(f"r.toml:{line}:")


def test_params_validate_all_or_nothing() -> None:
    p = DemoParams.from_mapping({"lane": 1})
    with pytest.raises(ConfigError, match="not one of"):
        p.update({"lane": 2, "mode": "fancy"})
    assert p.lane == 1  # nothing applied
    with pytest.raises(ConfigError, match="cross-field"):
        p.update({"mode": "classical", "lane": 3})
    assert (p.lane, p.mode) == (1, "study")
    assert p.update({"lane": 3}) == {"lane": 3}
    assert p.update({"lane": 3}) == {}  # unchanged values are not changes
    with pytest.raises(ConfigError, match="only at start"):
        p.update({"rate_hz": 100.0})
    with pytest.raises(ConfigError, match="not finite"):
        p.update({"gains": [1.0, float("nan")]})
    with pytest.raises(ConfigError, match="expected an integer"):
        p.update({"lane": True})


def test_locate_key_follows_tables_and_dotted_keys() -> None:
    text = '[a]\nx = 1\n[services.physics]\nrate_hz = 2\nvehicle.mass = 3\n[[process]]\nservice = "p"\n'
    assert locate_key(text, "a.x") == 2
    assert locate_key(text, "services.physics.rate_hz") == 4
    assert locate_key(text, "services.physics.vehicle.mass") == 5
    assert locate_key(text, "services.physics.missing") == 3  # the table, when the key is absent
    assert locate_key(text, "nowhere.at.all") is None


def test_config_show_prints_the_effective_config(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text('[rig]\nname = "bench"\n[zenoh]\nlease_ms = 2000\n')
    out = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "config", "show", "--config", str(rig)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert 'rig = "bench"' in out.stdout and "lease_ms = 2000" in out.stdout
    assert str(rig) in out.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[rig]\nname = "ok"\n\n[zenoh]\nmode = "routr"\n')
    out = subprocess.run(
        [sys.executable, "-m", "drivesim.services.cli", "config", "show", "--config", str(bad)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert f"{bad}:5: zenoh.mode: must be 'peer' or 'client'" in out.stderr


def test_relative_folders_and_protocol_files_in_a_rig_file_are_relative_to_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig_dir = tmp_path / "lab"
    (rig_dir / "protocols").mkdir(parents=True)
    (rig_dir / "protocols" / "short.toml").write_text("")
    (rig_dir / "rig.toml").write_text(
        '[services.recorder]\noutput_dir = "runs"\n'
        '[services.experiment]\nresults_dir = "../shared/results"\nprotocol = "protocols/short.toml"\n'
    )
    (rig_dir / "shipped.toml").write_text('[services.experiment]\nprotocol = "study"\n')
    monkeypatch.chdir(tmp_path / "lab" / "protocols")  # anywhere but the rig file's folder

    cfg = load_rig(Path("..") / "rig.toml")
    assert cfg.services["recorder"]["output_dir"] == str(rig_dir.resolve() / "runs")
    assert Path(cfg.services["experiment"]["results_dir"]).resolve() == (tmp_path / "shared" / "results").resolve()
    assert Path(cfg.services["experiment"]["protocol"]).resolve() == (rig_dir / "protocols" / "short.toml").resolve()
    assert load_rig(rig_dir / "shipped.toml").services["experiment"]["protocol"] == "study"  # a shipped name


# ---------------------------------------------------------------- loopback and json5 overrides


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.8.9.10", True),  # all of 127.0.0.0/8 is loopback
        ("localhost", True),  # the literal name only (RFC 6761)
        ("LOCALHOST", True),
        ("::1", True),
        ("[::1]", True),
        ("::ffff:127.0.0.1", True),  # IPv4-mapped loopback
        ("127.evil.example", False),  # a name that merely starts like a loopback address
        ("127.0.0.1.nip.io", False),
        ("localhost.evil.example", False),
        ("evil-localhost", False),
        ("0.0.0.0", False),  # every interface
        ("::", False),
        ("10.0.0.1", False),
        ("192.168.50.1", False),
        ("::ffff:10.0.0.1", False),
        ("128.0.0.1", False),
        ("[::1", False),
        ("", False),
    ],
)
def test_loopback_is_judged_by_address(host: str, loopback: bool) -> None:
    from drivesim.common.config import is_loopback, is_loopback_host

    assert is_loopback_host(host) is loopback
    if host and not host.startswith("["):
        in_endpoint = f"[{host}]" if ":" in host else host
        assert is_loopback(f"tcp/{in_endpoint}:7447") is loopback


def test_a_plain_link_to_a_name_that_only_looks_like_loopback_is_refused() -> None:
    with pytest.raises(ConfigError, match="leaves loopback without TLS") as err:
        parse_rig('[zenoh]\nrouter = "tcp/127.evil.example:7447"\n', "r.toml")
    assert err.value.line == 2
    assert parse_rig('[zenoh]\nrouter = "tcp/[::1]:7447"\n', "r.toml").zenoh.router == "tcp/[::1]:7447"


@pytest.mark.parametrize(
    "path",
    [
        "listen/endpoints",
        "connect/endpoints",
        "listen",  # the table that holds the endpoints: replaced with Zenoh's every-interface default
        "scouting/multicast/enabled",
        "scouting/gossip/enabled",
        "mode",
        "transport/link/tls/enable_mtls",
        "transport/link/tls",
        "transport/link",  # replacing it drops the TLS block
        "transport",
        "transport/auth/usrpwd/user",
        "transport/link/protocols",
        "access_control",
        "access_control/default_permission",
        "adminspace/permissions/write",
        "namespace",
        "plugins_loading/enabled",
        "/access_control",  # a leading slash is the same path
    ],
)
def test_json5_overrides_may_not_touch_security_settings(path: str) -> None:
    text = (
        '[rig]\nname = "lab"\n\n[zenoh]\nlease_ms = 500\n\n'
        f'[zenoh.json5]\n"connect/retry/period_init_ms" = 100\n"{path}" = true\n'
    )
    with pytest.raises(ConfigError, match="security setting") as err:
        parse_rig(text, "rig.toml")
    assert err.value.source == "rig.toml" and err.value.line == 9
    assert err.value.key == f"zenoh.json5.{path}"
    assert str(err.value).startswith(f"rig.toml:9: zenoh.json5.{path}: ")


def test_allowed_json5_overrides_reach_zenoh() -> None:
    import json

    from drivesim.common.bus import zenoh_config

    text = '[zenoh]\njson5 = { "transport/link/tx/batch_size" = 8192, "listen/timeout_ms" = 2000 }\n'
    cfg = parse_rig(text, "rig.toml")
    built = json.loads(str(zenoh_config(cfg.zenoh, "client")))
    assert built["transport"]["link"]["tx"]["batch_size"] == 8192
    assert built["listen"]["timeout_ms"] == 2000
    assert built["scouting"]["multicast"]["enabled"] is False  # the rig's own settings stay
