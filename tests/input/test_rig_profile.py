"""A mapping profile named in a rig file is found next to the rig file, wherever drivesim runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivesim.common.config import load_rig
from drivesim.common.runtime import build_core
from drivesim.services.input.profile import load_profile, profile_to_toml
from drivesim.services.input.service import InputService


def _write_profile(path: Path, name: str) -> None:
    base = load_profile("g920")
    text = profile_to_toml(base).replace(f'name = "{base.name}"', f'name = "{name}"', 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def _input_core(rig_file: Path) -> InputService:
    core = build_core(InputService, load_rig(rig_file), "main")
    assert isinstance(core, InputService) and core.mapper is not None
    return core


@pytest.mark.parametrize("relative", ["wheels/lab-wheel.toml", "lab-wheel.toml", "./wheels/../lab-wheel.toml"])
def test_a_relative_profile_resolves_from_the_rig_files_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, relative: str
) -> None:
    rig_dir = tmp_path / "rig"
    (rig_dir / "wheels").mkdir(parents=True)
    target = (rig_dir / relative).resolve()
    _write_profile(target, "lab-wheel")
    rig_file = rig_dir / "lab.toml"
    rig_file.write_text(f'[services.input]\nbackend = "evdev"\nprofile = "{relative}"\n')
    # Elsewhere, with a decoy of the same relative name that must not be the one read.
    elsewhere = tmp_path / "elsewhere"
    _write_profile(elsewhere / relative, "decoy")
    monkeypatch.chdir(elsewhere)

    core = _input_core(Path("..") / "rig" / "lab.toml")  # the rig file by a relative path, too
    assert core.mapper is not None
    assert core.mapper.profile.name == "lab-wheel"
    assert Path(core.p.profile) == rig_dir.resolve() / relative


def test_absolute_profiles_and_shipped_names_are_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    absolute = tmp_path / "abs" / "wheel.toml"
    _write_profile(absolute, "absolute-wheel")
    rig_dir = tmp_path / "rig"
    rig_dir.mkdir()
    (rig_dir / "a.toml").write_text(f'[services.input]\nbackend = "evdev"\nprofile = "{absolute}"\n')
    (rig_dir / "b.toml").write_text('[services.input]\nbackend = "evdev"\nprofile = "gamepad"\n')
    monkeypatch.chdir(tmp_path)

    a = _input_core(rig_dir / "a.toml")
    assert a.p.profile == str(absolute)
    assert a.mapper is not None and a.mapper.profile.name == "absolute-wheel"
    b = _input_core(rig_dir / "b.toml")
    assert b.p.profile == "gamepad"
    assert b.mapper is not None and b.mapper.profile.name == load_profile("gamepad").name
