"""Step 1 acceptance with real processes and a real Zenoh router: nothing mocked.

The two services are small test cores (tests/support/echo_services.py) run by the real
`drivesim run`; the router is the real `drivesim router`; the launcher is the real `drivesim up`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import pytest

from drivesim.common.messages import ControlRequest, ParamChange, Status
from drivesim.common.runtime import wait_until

from .conftest import Rig

pytestmark = pytest.mark.slow

TALKER = "echo_services:Talker"
LISTENER = "echo_services:Listener"


def status_of(bus, service: str, instance: str = "main") -> Status | None:
    res = bus.query("status", timeout_s=1.0, service=service, instance=instance)
    return res.replies[0][1] if res.replies else None


def listener_count(bus) -> int:
    st = status_of(bus, "listener")
    return int(st.detail["count"]) if st else -1


def process_gone(pid: int) -> bool:
    """True when the process no longer runs (a zombie waiting to be reaped counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_two_services_exchange_typed_messages_status_and_params(rig: Rig) -> None:
    rig.drivesim("run", TALKER, "--set", "rate_hz=100")
    rig.drivesim("run", LISTENER)
    with rig.client() as bus:
        changes = bus.subscriber("params", "queue", service="listener", instance="main")
        assert wait_until(lambda: listener_count(bus) > 20, 20.0), "the listener never received controls"

        st = status_of(bus, "listener")
        assert st is not None
        assert st.service == "listener" and st.lifecycle.value == "running"
        assert st.detail["last_throttle"] == pytest.approx(0.25)  # the talker's default, sent across
        assert st.rates_hz["in:controls"] > 20.0
        assert st.counters["in:controls:rejected"] == 0

        # A valid change is applied and published on the recorded params key.
        res = bus.query(
            "control", ControlRequest(op="params.set", args={"gain": 2.5}), service="listener", instance="main"
        )
        reply = res.replies[0][1]
        assert reply.ok, reply.error
        change = changes.wait_for(lambda m: m.source != "config", 5.0)
        assert isinstance(change, ParamChange) and change.changed == {"gain": 2.5}
        assert change.params["gain"] == 2.5
        got = bus.query("control", ControlRequest(op="params.get"), service="listener", instance="main")
        assert got.replies[0][1].result["gain"] == 2.5

        # Invalid changes are refused with a reason and leave the parameters as they were.
        for bad, words in (({"gain": 50}, "maximum"), ({"gain": "x"}, "number"), ({"nope": 1}, "unknown")):
            r = bus.query("control", ControlRequest(op="params.set", args=bad), service="listener", instance="main")
            refused = r.replies[0][1]
            assert not refused.ok and words in refused.error
        got = bus.query("control", ControlRequest(op="params.get"), service="listener", instance="main")
        assert got.replies[0][1].result["gain"] == 2.5

        # The talker's change reaches the listener's decoded messages.
        r = bus.query("control", ControlRequest(op="params.set", args={"throttle": 0.75}), service="talker")
        assert r.replies[0][1].ok
        assert wait_until(
            lambda: (s := status_of(bus, "listener")) is not None and s.detail["last_throttle"] == 0.75, 10.0
        )

        # Status puts the registry's rate next to the measured one, per key: 100 Hz on the 90 Hz
        # controls key is within the tolerance; at 40 Hz `drivesim status` shows it as off.
        def talker_rate() -> dict:
            st = status_of(bus, "talker")
            return st.detail["rates"]["input/controls"] if st else {}

        assert wait_until(lambda: talker_rate().get("off") is False, 15.0), talker_rate()
        assert talker_rate()["declared_hz"] == 90.0 and 80.0 < talker_rate()["measured_hz"] < 120.0
        r = bus.query("control", ControlRequest(op="params.set", args={"rate_hz": 40.0}), service="talker")
        assert r.replies[0][1].ok
        assert wait_until(lambda: talker_rate().get("off") is True, 15.0), talker_rate()
        shown = rig.run_cli("status", "--timeout", "1")
        assert "RATE OFF input/controls:" in shown.stdout and "90 Hz in the registry" in shown.stdout, shown.stdout
        rows = json.loads(rig.run_cli("status", "--timeout", "1", "--json").stdout)
        (talker,) = [row for row in rows if row["service"] == "talker"]
        assert [line.split(":")[0] for line in talker["rates_off"]] == ["input/controls"]


def _status_names(rig: Rig) -> set[str]:
    out = rig.run_cli("status", "--json", "--timeout", "1")
    return {f"{r['service']}/{r['instance']}" for r in json.loads(out.stdout or "[]")}


def test_liveliness_follows_clean_stop_and_kill_9(rig: Rig) -> None:
    proc = rig.drivesim("run", LISTENER, "--instance", "one")
    assert wait_until(lambda: "listener/one" in _status_names(rig), 20.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=5) == 0
    assert wait_until(lambda: "listener/one" not in _status_names(rig), 10.0)

    proc = rig.drivesim("run", LISTENER, "--instance", "two")
    assert wait_until(lambda: "listener/two" in _status_names(rig), 20.0)
    proc.kill()
    proc.wait()
    assert wait_until(lambda: "listener/two" not in _status_names(rig), 10.0)
    assert "router/main" in _status_names(rig)


def test_malformed_payloads_are_counted_and_dropped(rig: Rig) -> None:
    rig.drivesim("run", LISTENER)
    with rig.client() as bus:
        assert wait_until(lambda: status_of(bus, "listener") is not None, 20.0)
        pub = bus.publisher("controls")
        good = {
            "steering_wheel_angle": 0.0,
            "throttle": 0.5,
            "brake": 0.0,
            "throttle_raw": 0.5,
            "brake_raw": 0.0,
            "gear_selector": "D",
        }
        bad_payloads = [
            os.urandom(64),
            b"",
            msgpack.packb([1, 2, 3]),
            msgpack.packb({**good, "throttle": float("nan")}),
            msgpack.packb({**good, "brake": float("inf")}),
            msgpack.packb({**good, "gear_selector": "X"}),
            msgpack.packb({**good, "steering_wheel_angle": "left"}),
            msgpack.packb({k: v for k, v in good.items() if k != "throttle"}),
        ]
        for payload in bad_payloads:
            pub.put_raw(payload)
        pub.put_raw(msgpack.packb(good))

        def settled() -> bool:
            st = status_of(bus, "listener")
            return st is not None and st.counters.get("in:controls:rejected", 0) == len(bad_payloads)

        assert wait_until(settled, 10.0), status_of(bus, "listener")
        st = status_of(bus, "listener")
        assert st is not None
        assert st.counters["bad_payload:input/controls"] == len(bad_payloads)
        assert "controls" in st.last_error or st.last_error == ""
        # Still alive and still receiving: a good message after the garbage was taken.
        assert wait_until(lambda: listener_count(bus) == 1, 5.0)
        pub.put_raw(msgpack.packb(good))
        assert wait_until(lambda: listener_count(bus) == 2, 5.0)


def _write_profile(tmp_path: Path) -> Path:
    path = tmp_path / "test-profile.toml"
    path.write_text(
        'name = "test"\n'
        f'[[process]]\nservice = "talker"\ncore = "{TALKER}"\n'
        f'[[process]]\nservice = "listener"\ncore = "{LISTENER}"\n'
    )
    return path


def _pids(rig: Rig) -> dict[str, int]:
    out = rig.run_cli("status", "--json", "--timeout", "1")
    return {f"{r['service']}/{r['instance']}": r["pid"] for r in json.loads(out.stdout or "[]") if r["pid"]}


def test_up_restarts_a_crashed_service_and_ctrl_c_stops_everything(bare_rig: Rig, tmp_path: Path) -> None:
    rig = bare_rig
    launcher = rig.drivesim("up", "--profile", str(_write_profile(tmp_path)), stderr=subprocess.PIPE)
    want = {"router/main", "talker/main", "listener/main"}
    assert wait_until(lambda: set(_pids(rig)) >= want, 30.0), _pids(rig)
    pids = _pids(rig)

    os.kill(pids["listener/main"], signal.SIGKILL)
    assert wait_until(lambda: _pids(rig).get("listener/main") not in (None, pids["listener/main"]), 20.0)
    pids = _pids(rig)
    assert set(pids) >= want

    launcher.send_signal(signal.SIGINT)  # what Ctrl-C sends
    t0 = time.monotonic()
    launcher.wait(timeout=10)
    children = [pids[name] for name in want]
    assert wait_until(lambda: all(process_gone(pid) for pid in children), 2.0 - (time.monotonic() - t0))
    assert launcher.returncode == 0
    log = launcher.stderr.read().decode() if launcher.stderr else ""
    assert "restart 1" in log and "all processes stopped" in log


def test_up_with_an_unknown_profile_says_what_exists(bare_rig: Rig) -> None:
    out = bare_rig.run_cli("up", "--profile", "nosuch")
    assert out.returncode == 2
    assert "no profile named 'nosuch'" in out.stderr and "embedded" in out.stderr
