"""Protocol files: the shipped ones load and expand as the study says; errors name file, line and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivesim.common.config import ConfigError
from drivesim.services.experiment.protocol import builtin_names, load_protocol, parse_protocol


def test_the_study_protocol_is_the_papers() -> None:
    p = load_protocol("study")
    assert p.trials == 6
    assert (p.start_distance, p.start_lane, p.on_crash) == (0.0, 0, "next")
    fam = p.steps[0]
    assert (fam.kind, fam.duration_s, fam.car) == ("familiarise", 120.0, "hold")
    laps = [s for s in p.steps if s.kind == "drive"]
    assert [s.name for s in laps] == [f"lap {i}" for i in range(1, 7)]
    # Every lap is followed by its SSQ with the car held; the last step is the standing SSQ.
    for lap in laps:
        after = p.steps[lap.index + 1]
        assert (after.kind, after.trial, after.car, after.location) == ("questionnaire", lap.trial, "hold", "seated")
    post = p.steps[-1]
    assert (post.kind, post.location, post.car, post.platform, post.exposed) == (
        "post_exposure",
        "standing",
        "park",
        "park",
        False,
    )
    assert builtin_names() == ["demo", "study"]


def test_the_demo_protocol_is_short() -> None:
    p = load_protocol("demo")
    assert p.trials == 1 and p.steps[0].duration_s == 20.0


GOOD = """name = "t"
[end]
on_crash = "stop"

[[phase]]
name = "fam"
kind = "familiarise"
duration_s = 5

[[phase]]
name = "laps"
kind = "drive"
laps = 2
"""


@pytest.mark.parametrize(
    ("text", "line", "key", "words"),
    [
        (GOOD.replace("laps = 2", "laps = 0"), 13, "phase[1].laps", "whole number"),
        (GOOD.replace('kind = "drive"', 'kind = "drve"'), 12, "phase[1].kind", "not one of"),
        (GOOD.replace("duration_s = 5", "duration_s = 5\nlaps = 3"), 9, "phase[0].laps", "unknown key"),
        (GOOD.replace('on_crash = "stop"', 'on_crash = "retry"'), 3, "end.on_crash", "not one of"),
        (GOOD.replace("duration_s = 5", "duration_s = -1"), 8, "phase[0].duration_s", ">= 0"),
        (GOOD.replace("laps = 2", 'laps = 2\ncar = "hold"'), 14, "phase[1].car", "drives the car"),
        (GOOD + '\n[[phase]]\nname = "fam"\nkind = "break"\n', 16, "phase[2].name", "comes earlier"),
        (GOOD.replace('name = "t"', 'title = "t"'), 1, "title", "unknown key"),
        (GOOD + '[[phase]]\nname = "p"\nkind = "post_exposure"\n[[phase]]\nname = "b"\nkind = "break"\n', None, "phase",
         "comes last"),
    ],
)  # fmt: skip
def test_errors_name_the_file_the_line_and_the_key(text: str, line: int | None, key: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_protocol(text, "lab/p.toml")
    e = err.value
    assert (e.source, e.key) == ("lab/p.toml", key)
    if line is not None:
        assert e.line == line, str(e)
    assert words in e.reason
    assert str(e).startswith(f"lab/p.toml:{line}: {key}:" if line else "lab/p.toml")


def test_bad_toml_and_unknown_names(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[phase]\n')
    with pytest.raises(ConfigError, match=r"bad.toml:2: not valid TOML"):
        load_protocol(str(bad))
    with pytest.raises(ConfigError, match="no protocol named 'nosuch'; shipped: demo, study"):
        load_protocol("nosuch")
