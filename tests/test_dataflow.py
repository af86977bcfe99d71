"""`drivesim graph`: a profile's dataflow from the registry, who publishes and reads each key on
which host, and the inputs that stay silent because nothing in the profile publishes them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drivesim.services import cli
from drivesim.services.dataflow import dataflow, render, unpublished_reads
from drivesim.services.deploy_profiles import deploy_profile_names, load_deploy_profile, parse_deploy_profile

TWO_HOSTS = """
name = "t"
router_host = "pc"
[[process]]
service = "physics"
host = "pc"
[[process]]
service = "cueing"
instance = "a"
host = "pc"
[[process]]
service = "platform"
host = "box"
[[process]]
service = "recorder"
host = "pc"
"""


def test_each_key_names_its_publishers_and_readers_with_their_hosts() -> None:
    rows = {f.key: f for f in dataflow(parse_deploy_profile(TWO_HOSTS, "t.toml"))}
    assert rows["physics/state"].publishers == ("physics/main@pc",)
    assert set(rows["physics/state"].readers) == {"cueing/a@pc", "platform/main@box"}
    assert rows["cueing/{instance}/command"].publishers == ("cueing/a@pc",)
    assert rows["cueing/{instance}/command"].readers == ("platform/main@box",)
    assert rows["platform/state"].readers == ("cueing/a@pc",)
    # The recorder takes every key raw: it is not listed as a reader of any.
    assert not any("recorder" in r for f in rows.values() for r in f.readers)
    assert "status/{service}/{instance}" not in rows and "alive/{service}/{instance}" not in rows
    # No input in the profile: physics reads controls nobody publishes here; said once, by key.
    assert rows["input/controls"].unpublished and rows["input/controls"].readers == ("physics/main@pc",)
    silent = unpublished_reads(parse_deploy_profile(TWO_HOSTS, "t.toml"))
    assert [line.split(":")[0] for line in silent] == ["input/controls", "experiment/{instance}/engaged"]
    assert "NOTHING IN THIS PROFILE -> physics/main@pc" in render(parse_deploy_profile(TWO_HOSTS, "t.toml"))


@pytest.mark.parametrize("name", deploy_profile_names())
def test_every_shipped_profile_has_its_frame_path_published(name: str) -> None:
    rows = {f.key: f for f in dataflow(load_deploy_profile(name))}
    for key in ("physics/state", "cueing/{instance}/command", "platform/state"):
        assert rows[key].publishers and rows[key].readers, (name, key)


def test_the_command_prints_the_rows_as_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    profile = tmp_path / "t.toml"
    profile.write_text(TWO_HOSTS)
    assert cli.run_command(["graph", "--profile", str(profile), "--json"]) == 0
    rows = {r["key"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["input/controls"]["unpublished"] is True and rows["physics/state"]["unpublished"] is False
    assert rows["physics/state"]["rate_hz"] == 90.0
    assert cli.run_command(["graph", "--profile", str(profile)]) == 0
    assert "silent input: input/controls: read by physics/main@pc" in capsys.readouterr().out
