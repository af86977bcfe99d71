"""The recorder with real processes and a real router: no loss at 1000 Hz, unknown and malformed
payloads kept byte for byte, control operations, rotation, and every file opened by the official
MCAP reader."""

from __future__ import annotations

import json
import os
from pathlib import Path

import msgpack
import pytest

from drivesim.common.recording import open_recording
from drivesim.common.runtime import wait_until

from ..conftest import Rig
from .conftest import (
    BURST,
    BURST_KEYS,
    burst_sent,
    channel_received,
    control,
    kill_9_mid_burst,
    read_recording,
    recording,
    run_tool,
    start_burst,
    start_recorder,
    status_of,
    wait_recording,
)

pytestmark = pytest.mark.slow

COUNT = 10_500  # per key, at 1000 Hz: 10.5 s of traffic


def test_1000_hz_on_three_keys_recorded_without_loss_and_odd_payloads_kept(rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    start_recorder(rig, out)
    with rig.client() as bus:
        wait_recording(bus)
        start_burst(rig, 1000, COUNT)
        prefix = bus.prefix
        unknown_key = f"{prefix}/lab/custom/blob"
        odd = [os.urandom(37), b"", b"\x00\xff not msgpack", msgpack.packb([1, 2, 3])]
        # A registry key with a payload its type rejects, and a key the registry does not know.
        bad_on_known = msgpack.packb({"seq": 0, "mode": 12})
        assert wait_until(lambda: burst_sent(bus) > 100, 20.0), "the publisher never started"
        for payload in odd:
            bus.session.put(unknown_key, payload)
        bus.session.put(f"{prefix}/platform/events", bad_on_known)

        assert wait_until(lambda: (st := status_of(bus, "burst")) is not None and st.detail["done"], 60.0)
        st = status_of(bus, "burst")
        assert st is not None
        for name in ("controls", "wheel_feedback", "physics_events"):
            assert st.counters[f"out:{name}:sent"] == COUNT  # the publisher's own sequence counters
        for key in BURST_KEYS:

            def all_received(key: str = key) -> bool:
                return channel_received(bus, key) == COUNT

            assert wait_until(all_received, 20.0), key
        rec_status = status_of(bus, "recorder")
        assert rec_status is not None and rec_status.detail["lost"] == 0
        reply = control(bus, "stop")
        assert reply.ok, reply.error
        path = Path(str(reply.result["path"]))

    assert path.parent == out and path.suffix == ".mcap" and path.exists()
    assert not list(out.glob("*.part")), "the clean close renames the .part file"
    rec = read_recording(path)
    for key in BURST_KEYS:
        full = f"{prefix}/{key}"
        assert rec.seqs(full) == list(range(COUNT)), f"{key}: lost or reordered messages"
        ch = rec.channels[full]
        assert ch.message_encoding == "msgpack"
        assert ch.metadata["zenoh.encoding"].startswith("application/msgpack;drivesim.")
        assert ch.metadata["key"] == full
        assert rec.schemas[full] is not None and rec.schemas[full].encoding == "jsonschema"
        assert json.loads(rec.schemas[full].data)["title"] == rec.schemas[full].name
        msgs = rec.messages[full]
        assert [m.sequence for m in msgs] == list(range(COUNT))  # the per-channel counter
        assert all(m.publish_time_ns > 0 and m.log_time_ns >= m.publish_time_ns - 50_000_000 for m in msgs)

    # Unknown key: no schema, raw bytes as they were put.
    assert [m.data for m in rec.messages[unknown_key]] == odd
    assert rec.schemas[unknown_key] is None
    assert rec.channels[unknown_key].metadata["zenoh.encoding"] == "zenoh/bytes"
    # Malformed on a registry key: kept on its channel, with that type's schema.
    assert [m.data for m in rec.messages[f"{prefix}/platform/events"]] == [bad_on_known]
    assert rec.schemas[f"{prefix}/platform/events"].name == "drivesim.PlatformEvent.v1"

    session = rec.metadata["drivesim.session"]
    assert session["rig"] == rig.name and session["software_version"]
    closing = rec.metadata["drivesim.recording_summary"]
    assert closing["lost_since_start"] == "0"
    channels = json.loads(closing["channels"])
    assert all(channels[f"{prefix}/{k}"]["lost"] == 0 and channels[f"{prefix}/{k}"]["gaps"] == 0 for k in BURST_KEYS)
    assert channels[f"{prefix}/input/controls"]["messages_in_file"] == COUNT

    # inspect, and the JSON export, read through the CLI; the export opens in the official reader.
    shown = run_tool("inspect", str(path), "--json")
    assert shown.returncode == 0, shown.stderr
    info = json.loads(shown.stdout)
    by_key = {c["key"]: c for c in info["channels"]}
    assert by_key[f"{prefix}/input/controls"]["messages"] == COUNT and info["lost"] == 0
    assert 500 < by_key[f"{prefix}/input/controls"]["rate_hz"] < 1500
    assert info["duration_s"] > 9.0
    exported = path.with_name("export.mcap")
    csv_dir = path.parent / "csv"
    done = run_tool("export", str(path), "--json", str(exported), "--csv", str(csv_dir))
    assert done.returncode == 0, done.stderr
    with open_recording(exported) as reader:
        assert reader.message_count() == sum(len(v) for v in rec.messages.values())
        seen = 0
        for e in reader.raw(f"{prefix}/physics/events"):
            schema = e.channel.schema
            assert e.channel.message_encoding == "json" and schema is not None and schema.encoding == "jsonschema"
            body = json.loads(e.data)
            assert body["seq"] == seen and body["detail"] == {"n": seen} and body["kind"] == "lap"
            seen += 1
        assert seen == COUNT
        raw = [json.loads(e.data) for e in reader.raw(unknown_key)]
    assert raw[0].keys() == {"raw_base64"}  # garbage stays visible
    rows = (csv_dir / "input.controls.csv").read_text().splitlines()
    assert len(rows) == COUNT + 1
    header = rows[0].split(",")
    assert {"log_time_ns", "seq", "steering_wheel_angle", "buttons.0"} <= set(header)


def test_start_split_stop_ids_and_rotation(rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    start_recorder(rig, out, "autostart=false", "max_file_s=1.5")
    with rig.client() as bus:
        assert wait_until(lambda: status_of(bus, "recorder") is not None, 20.0)
        assert not recording(bus)
        events = bus.subscriber("recorder_events", "queue")
        start_burst(rig, 200, 100_000)
        assert wait_until(lambda: burst_sent(bus) > 10, 20.0)

        refused = control(bus, "split")
        assert not refused.ok and "not recording" in refused.error
        bad = control(bus, "start", session_id="a/b")
        assert not bad.ok and "session_id" in bad.error
        started = control(bus, "start", session_id="S01", participant_id="P07")
        assert started.ok, started.error
        first = Path(str(started.result["path"]))
        assert "S01_P07" in first.name
        assert wait_until(lambda: channel_received(bus, "input/controls") > 50, 10.0)
        split = control(bus, "split")
        assert split.ok, split.error
        assert split.result["closed"] == str(first)
        # Rotation by time: at least one more file within a few seconds.
        assert wait_until(lambda: len(list(out.glob("*.mcap"))) >= 3, 10.0), list(out.iterdir())
        stopped = control(bus, "stop")
        assert stopped.ok and stopped.result["recording"] is False
        assert not recording(bus)
        kinds: list[str] = []

        def saw_stopped() -> bool:
            kinds.extend(e.msg.kind.value for e in events.drain())
            return "stopped" in kinds

        assert wait_until(saw_stopped, 5.0)

    assert kinds[0] == "started" and "split" in kinds
    files = sorted(out.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    assert not list(out.glob("*.part"))
    seqs: list[int] = []
    for path in files:
        rec = read_recording(path)
        assert rec.metadata["drivesim.session"]["session_id"] == "S01"
        assert rec.metadata["drivesim.session"]["participant_id"] == "P07"
        assert "drivesim.recording_summary" in rec.metadata
        seqs += rec.seqs(f"drivesim/{rig.name}/input/controls")
    # The files follow on from each other: no message lost or doubled at a split.
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


# R24 asks for 20 kills: DRIVESIM_R24_KILLS=20 by hand (about 15 s each); CI runs 1.
R24_KILLS = int(os.environ.get("DRIVESIM_R24_KILLS", "1"))


def test_kill_9_mid_session_then_recover_keeps_all_but_the_last_second(rig: Rig, tmp_path: Path) -> None:
    rate = 500
    lost: list[int] = []  # per key and kill: sent by the kill, not in the recovered file
    for trial in range(R24_KILLS):
        out = tmp_path / f"runs-{trial}"
        recorder = start_recorder(rig, out, "flush_interval_s=0.5")
        with rig.client() as bus:
            wait_recording(bus)
            sent_at_kill = kill_9_mid_burst(rig, bus, recorder, rate)
            # The next trial's burst counts from 0 again: this one goes first.
            for burst in [p for p in rig.procs if BURST in p.args and p.poll() is None]:  # type: ignore[operator]
                burst.terminate()
                burst.wait(timeout=10)
        parts = list(out.glob("*.mcap.part"))
        assert len(parts) == 1 and not list(out.glob("*.mcap")), trial

        done = run_tool("recover", str(parts[0]), "--json")
        assert done.returncode == 0, (trial, done.stderr)
        report = json.loads(done.stdout)
        fixed = Path(report["output"])
        assert fixed.name == parts[0].name.removesuffix(".part")
        rec = read_recording(fixed)  # the official reader opens it, summary and all
        with open_recording(fixed) as reader:
            count = reader.message_count()
        assert count is not None and count > 0
        assert "drivesim.session" in rec.metadata and "drivesim.recovered" in rec.metadata
        for key in BURST_KEYS:
            seqs = rec.seqs(f"drivesim/{rig.name}/{key}")
            assert seqs == list(range(len(seqs))), f"trial {trial}, {key}: a hole inside the recovered part"
            missing = sent_at_kill - len(seqs)
            # What a crash may lose: the open chunk (≤ flush_interval_s) plus what was in flight.
            assert 0 <= missing <= rate * 1.0, (
                f"trial {trial}, {key}: {missing} of {sent_at_kill} lost (> 1 s at {rate} Hz)"
            )
            lost.append(missing)
        if R24_KILLS > 1:
            print(f"R24 kill {trial + 1}: {sent_at_kill} sent, lost {lost[-3:]} per key", flush=True)
    worst = max(lost)
    print(f"\nR24: {R24_KILLS} kill -9 + recover, at most {worst} messages ({worst / rate:.2f} s at {rate} Hz) lost")


def test_physics_at_1000_hz_with_live_controls_recorded_without_loss(rig: Rig, tmp_path: Path) -> None:
    """The physics service as the frame clock at 1000 Hz, driven by a talker, its listener answering
    with wheel feedback: 20 s of the real services, every message of each recorded."""
    out = tmp_path / "runs"
    start_recorder(rig, out)
    with rig.client() as bus:
        wait_recording(bus)
        rig.drivesim("run", "physics", "--set", "rate_hz=1000")
        rig.drivesim("run", "echo_services:Talker", "--set", "rate_hz=1000")
        rig.drivesim("run", "echo_services:Listener")
        assert wait_until(lambda: channel_received(bus, "physics/state") > 0, 30.0)
        assert wait_until(lambda: channel_received(bus, "physics/state") > 20_000, 45.0)
        sent = {}
        for service, counter, key in (
            ("physics", "out:state:sent", "physics/state"),
            ("talker", "out:controls:sent", "input/controls"),
            ("listener", "out:feedback:sent", "input/feedback"),
        ):
            st = status_of(bus, service)
            assert st is not None, service
            sent[key] = st.counters[counter]
        # Everything published up to now has reached the recorder before we stop it.
        for key, n in sent.items():

            def caught_up(key: str = key, n: int = n) -> bool:
                return channel_received(bus, key) >= n

            assert wait_until(caught_up, 10.0), key
        reply = control(bus, "stop")
        assert reply.ok, reply.error
    rec = read_recording(Path(str(reply.result["path"])))
    for key, n in sent.items():
        seqs = rec.seqs(f"drivesim/{rig.name}/{key}")
        first = seqs[0]
        assert seqs == list(range(first, first + len(seqs))), f"{key}: a gap inside the recording"
        assert first + len(seqs) >= n, f"{key}: {first + len(seqs)} recorded up to, {n} sent"
        # These services publish from their first moment; what they put before Zenoh routed the
        # recorder's subscription to their new session goes nowhere (discovery, not recording).
        assert first < 200, f"{key}: recording began at seq {first}"
    assert json.loads(rec.metadata["drivesim.recording_summary"]["lost_since_start"]) == 0
    params = json.loads(rec.metadata["drivesim.params"].get("physics/main", "{}"))
    assert params == {} or params["rate_hz"] == 1000.0
