"""LSL outlets and inlets for real (pylsl, liblsl). LSL's resolver multicasts onto the LAN by
default, so these run only inside a network namespace of their own with nothing but ``lo``
(``test_lsl_netns.py`` starts them there with ``unshare -n``); liblsl is also told to keep to
this machine. Not collected by a plain ``pytest`` run (no ``test_`` prefix)."""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

LSL_CONFIG = "[multicast]\nResolveScope = machine\n[lab]\nKnownPeers = {127.0.0.1}\n"


def interfaces() -> list[str]:
    """This network namespace's interfaces (/proc/net/dev is per namespace; /sys/class/net is not)."""
    lines = Path("/proc/net/dev").read_text().splitlines()[2:]
    return sorted(line.split(":", 1)[0].strip() for line in lines)


if interfaces() != ["lo"]:
    pytest.skip("LSL tests run only in a network namespace with nothing but lo", allow_module_level=True)

import pylsl  # noqa: E402

pylsl.set_config_content(LSL_CONFIG)  # before any other LSL call

from drivesim.common.messages import Pose  # noqa: E402
from drivesim.common.runtime import Inbox, Received, wait_until  # noqa: E402
from drivesim.services.lsl.service import LslParams, LslService  # noqa: E402
from tests.conftest import Rig  # noqa: E402
from tests.foxglove.test_bridge import platform_state, vehicle_state  # noqa: E402
from tests.recorder.conftest import read_recording, start_recorder, status_of  # noqa: E402

from .session import scripted_session  # noqa: E402


def test_only_loopback_here() -> None:
    assert interfaces() == ["lo"]  # nothing LSL sends can leave this machine


def _inlet(name: str) -> pylsl.StreamInlet:
    found = pylsl.resolve_byprop("name", name, minimum=1, timeout=10.0)
    assert found, f"stream {name} not found"
    inlet = pylsl.StreamInlet(found[0])
    inlet.open_stream(timeout=10.0)
    return inlet


def _lsl_minus_wall() -> float:
    a = pylsl.local_clock()
    wall = time.time()
    b = pylsl.local_clock()
    return (a + b) / 2 - wall


def test_an_inlet_receives_a_scripted_sessions_markers_in_order_with_their_event_times() -> None:
    tag = uuid.uuid4().hex[:8]
    core = LslService(LslParams(markers_name=f"markers-{tag}", state_name=f"state-{tag}"), "main")
    core.start(0)
    markers = _inlet(f"markers-{tag}")
    states = _inlet(f"state-{tag}")
    assert wait_until(lambda: core.markers_outlet.have_consumers() and core.state_outlet.have_consumers(), 10.0)

    t0 = time.time_ns() - 500_000_000  # the events happened half a second ago, 20 ms apart
    script = scripted_session(t0)
    for name, msg, _ in script:  # one arrival per step, as the shell hands them over
        inbox = Inbox()
        inbox.put_queued(name, [Received(msg, "k", 0, 0)])
        core.step(0, inbox)
    seat = platform_state(Pose(pitch=0.0, roll=0.0, yaw=0.0), Pose(pitch=0.02, roll=-0.01, yaw=0.0))
    inbox = Inbox()
    inbox.put_latest("platform", Received(seat, "k", 0, 0))
    inbox.put_queued("vehicle", [Received(vehicle_state(x=float(i), stamp_ns=t0 + i * 11_111_111, frame=i), "k", 0, 0)
                                 for i in range(3)])  # fmt: skip
    core.step(0, inbox)

    got: list[tuple[str, float]] = []
    deadline = time.monotonic() + 10.0
    while len(got) < len(script) and time.monotonic() < deadline:
        sample, ts = markers.pull_sample(timeout=0.5)
        if sample is not None:
            got.append((sample[0], ts + markers.time_correction()))
    assert [text for text, _ in got] == [want for _, _, want in script]
    offset = _lsl_minus_wall()
    for (_, ts), (_, msg, _) in zip(got, script, strict=True):
        assert ts == pytest.approx(msg.stamp_ns / 1e9 + offset, abs=0.003)  # the event's time, not the arrival's

    rows: list[tuple[list[float], float]] = []
    while len(rows) < 3 and time.monotonic() < deadline:
        sample, ts = states.pull_sample(timeout=0.5)
        if sample is not None:
            rows.append((sample, ts))
    assert [r[0][2] for r in rows] == [0.0, 1.0, 2.0]  # x
    assert rows[0][0][-3:] == pytest.approx([0.02, -0.01, 0.0])  # the seat's delivered pose
    assert rows[2][1] - rows[0][1] == pytest.approx(2 * 0.011111111, abs=0.001)


@pytest.mark.slow
def test_the_recorder_records_a_named_lsl_stream_with_its_clock_offsets(rig: Rig, tmp_path: Path) -> None:
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text(LSL_CONFIG)
    os.environ["LSLAPICFG"] = str(cfg)  # the recorder child keeps to this machine too
    name = f"eda-{uuid.uuid4().hex[:8]}"
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "EDA", 2, 100.0, "float32", f"test-{name}"))
    out = tmp_path / "runs"
    recorder = start_recorder(rig, out, f'lsl_inlets=["{name}"]')
    with rig.client() as bus:

        def inlet_state(key: str) -> Any:
            st = status_of(bus, "recorder")
            return st.detail.get("lsl_inlets", {}).get(name, {}).get(key) if st else None

        assert wait_until(lambda: inlet_state("state") == "recording" and outlet.have_consumers(), 30.0)
        pushed = []  # (LSL stamp, wall clock just before it, just after it)
        for i in range(50):
            before = time.time_ns()
            ts = pylsl.local_clock()
            after = time.time_ns()
            outlet.push_sample([float(i), 0.5 * i], ts)
            pushed.append((ts, before, after))
            time.sleep(0.002)  # a sensor's pace, not a wait for anything
        assert wait_until(lambda: (inlet_state("samples") or 0) >= 50, 20.0)
    recorder.terminate()
    recorder.wait(timeout=20)
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1
    rec = read_recording(files[0])
    key = f"lsl/{name}"
    msgs = rec.messages[key]
    assert rec.channels[key].message_encoding == "json" and rec.channels[key].metadata["lsl.type"] == "EDA"
    bodies = [json.loads(m.data) for m in msgs]
    assert [b["sample"] for b in bodies] == [[float(i), 0.5 * i] for i in range(50)]
    assert [b["timestamp"] for b in bodies] == pytest.approx([ts for ts, _, _ in pushed], abs=1e-6)
    assert all(abs(b["clock_offset"]) < 0.01 and b["local_timestamp"] == b["timestamp"] + b["clock_offset"]
               for b in bodies)  # fmt: skip
    # The sample's time on the wall clock: between the wall-clock reads around its stamp, give or
    # take the recorder's mapping (bracketed reads, best of five). One read after the push, as
    # before, put a preemption of the test between stamp and reference (5.5 ms once, in CI).
    for m, (_, before, after) in zip(msgs, pushed, strict=True):
        assert before - 1_000_000 <= m.log_time_ns <= after + 1_000_000, (before, m.log_time_ns, after)
