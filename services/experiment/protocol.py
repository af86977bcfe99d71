"""A study protocol as data: a TOML file of phases, validated at load, expanded into steps.

    name = "study"
    [start]                      # where each lap starts: the start line, left lane
    distance = 0.0
    lane = 0
    [end]                        # what ends a lap (a trial) early
    on_crash = "next"            # SSQ at once, then: next lap | repeat the lap | stop (post-exposure)
    max_lap_s = 0.0              # 0 = no limit; a longer lap ends by time
    max_exposure_s = 0.0         # 0 = no limit; reached while driving: SSQ at once, then post-exposure
    [[phase]]
    name = "familiarise"
    kind = "familiarise"         # familiarise | drive | questionnaire | break | post_exposure
    duration_s = 120.0
    car = "hold"                 # hold | drive | park
    platform = "hold"            # hold | drive | park

A ``drive`` phase of ``laps = N`` expands into N pairs of steps: ``lap k`` (car and platform as
the phase says) then ``ssq after lap k`` (car held, platform holding, seated). Errors name the
file, the line and the key: ``study.toml:14: phase[1].laps: expected a whole number >= 1``.
"""

from __future__ import annotations

import hashlib
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from drivesim.common.config import ConfigError, locate_key

KINDS = ("familiarise", "drive", "questionnaire", "break", "post_exposure")
MODES = ("hold", "drive", "park")  # what the car or the platform does in a phase
CRASH_RULES = ("next", "repeat", "stop")
LOCATIONS = ("seated", "standing")

_TOP_KEYS = {"name", "description", "start", "end", "phase"}
_START_KEYS = {"distance", "lane"}
_END_KEYS = {"on_crash", "max_lap_s", "max_exposure_s"}
_PHASE_KEYS: dict[str, set[str]] = {
    "familiarise": {"duration_s", "car", "platform"},
    "drive": {"laps", "fms_interval_s", "car", "platform"},
    "questionnaire": {"location", "exposed", "car", "platform"},
    "break": {"duration_s", "exposed", "car", "platform"},
    "post_exposure": {"location", "car", "platform"},
}
# What a phase does when the file leaves it out.
_DEFAULT_MODES = {
    "familiarise": ("hold", "hold"),
    "drive": ("drive", "drive"),
    "questionnaire": ("hold", "hold"),
    "break": ("hold", "hold"),
    "post_exposure": ("park", "park"),
}


@dataclass(frozen=True)
class Step:
    """One step of the expanded protocol: what the engine runs, in order."""

    index: int
    name: str  # unique: 'familiarise', 'lap 3', 'ssq after lap 3', 'post'
    kind: str  # familiarise | drive | questionnaire | break | post_exposure
    car: str
    platform: str
    phase: str  # the protocol phase it comes from
    duration_s: float = 0.0  # familiarise, break; 0 = until the operator continues (break)
    trial: int = 0  # the lap a drive step drives or a questionnaire follows
    location: str = "seated"
    exposed: bool = True  # the exposure clock runs during it
    fms_interval_s: float = 0.0

    @property
    def is_questionnaire(self) -> bool:
        return self.kind in ("questionnaire", "post_exposure")

    @property
    def label(self) -> str:
        """How an SSQ taken in this step is labelled in results: 'lap 3', 'baseline', 'post'."""
        return f"lap {self.trial}" if self.trial else self.name


@dataclass(frozen=True)
class Protocol:
    name: str
    description: str
    source: str
    sha256: str  # of the file's text, stored with the session
    start_distance: float
    start_lane: int
    on_crash: str
    max_lap_s: float
    max_exposure_s: float
    steps: tuple[Step, ...]

    @property
    def trials(self) -> int:
        return sum(1 for s in self.steps if s.kind == "drive")

    def post_exposure_index(self) -> int | None:
        return next((s.index for s in self.steps if s.kind == "post_exposure"), None)

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "source": self.source,
            "sha256": self.sha256,
            "on_crash": self.on_crash,
            "max_lap_s": self.max_lap_s,
            "max_exposure_s": self.max_exposure_s,
            "start": {"distance": self.start_distance, "lane": self.start_lane},
            "steps": [s.name for s in self.steps],
        }


PROTOCOLS_DIR = "protocols"


def builtin_names() -> list[str]:
    folder = resources.files("drivesim.services.experiment").joinpath(PROTOCOLS_DIR)
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def load_protocol(name_or_path: str) -> Protocol:
    """A shipped protocol by name ('study', 'demo') or a protocol file."""
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.exists() or "/" in name_or_path:
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read the protocol: {exc.strerror}", "", str(path)) from None
        return parse_protocol(text, str(path))
    folder = resources.files("drivesim.services.experiment").joinpath(PROTOCOLS_DIR)
    entry = folder.joinpath(f"{name_or_path}.toml")
    if not entry.is_file():
        raise ConfigError(f"no protocol named {name_or_path!r}; shipped: {', '.join(builtin_names())}; or give a file")
    return parse_protocol(entry.read_text(), f"{PROTOCOLS_DIR}/{name_or_path}.toml")


class _Locator:
    """Errors with the file's name and the line of the key (the i-th [[phase]] block for phases)."""

    def __init__(self, text: str, source: str) -> None:
        self.text = text
        self.source = source
        lines = text.splitlines()
        self._phase_starts = [i for i, line in enumerate(lines) if line.strip().startswith("[[phase]]")]
        self._lines = lines

    def error(self, reason: str, key: str, phase: int | None = None, sub: str = "") -> ConfigError:
        if phase is None:
            return ConfigError(reason, key, self.source, locate_key(self.text, key))
        line: int | None = None
        if phase < len(self._phase_starts):
            start = self._phase_starts[phase]
            end = self._phase_starts[phase + 1] if phase + 1 < len(self._phase_starts) else len(self._lines)
            block = "\n".join(self._lines[start:end])
            found = locate_key(block, f"phase.{sub}") if sub else 1
            line = start + (found or 1)
        return ConfigError(reason, f"{key}.{sub}" if sub else key, self.source, line)


def _number(value: Any, minimum: float, fail: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= minimum:
        raise fail(f"expected a number >= {minimum:g}, got {value!r}")
    return float(value)


def _whole(value: Any, minimum: int, maximum: int, fail: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        raise fail(f"expected a whole number from {minimum} to {maximum}, got {value!r}")
    return value


def _choice(value: Any, choices: tuple[str, ...], fail: Any) -> str:
    if value not in choices:
        raise fail(f"{value!r} is not one of {', '.join(choices)}")
    return str(value)


def parse_protocol(text: str, source: str = "<string>") -> Protocol:
    """Validate a protocol file's text and expand it into steps."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        line = int(m.group(1)) if m else None
        raise ConfigError(f"not valid TOML: {exc}", "", source, line) from None
    loc = _Locator(text, source)

    def top(key: str) -> Any:
        return lambda reason: loc.error(reason, key)

    for key in data:
        if key not in _TOP_KEYS:
            raise loc.error(f"unknown key; known: {', '.join(sorted(_TOP_KEYS))}", key)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise loc.error("every protocol needs a name", "name")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise loc.error("expected a string", "description")

    start = data.get("start", {})
    end = data.get("end", {})
    for table, known, key in ((start, _START_KEYS, "start"), (end, _END_KEYS, "end")):
        if not isinstance(table, dict):
            raise loc.error("expected a table", key)
        for sub in table:
            if sub not in known:
                raise loc.error(f"unknown key; known: {', '.join(sorted(known))}", f"{key}.{sub}")
    start_distance = _number(start.get("distance", 0.0), 0.0, top("start.distance"))
    start_lane = _whole(start.get("lane", 0), 0, 3, top("start.lane"))
    on_crash = _choice(end.get("on_crash", "next"), CRASH_RULES, top("end.on_crash"))
    max_lap_s = _number(end.get("max_lap_s", 0.0), 0.0, top("end.max_lap_s"))
    max_exposure_s = _number(end.get("max_exposure_s", 0.0), 0.0, top("end.max_exposure_s"))

    phases = data.get("phase")
    if not isinstance(phases, list) or not phases:
        raise loc.error("a protocol needs at least one [[phase]]", "phase")
    steps: list[Step] = []
    names: set[str] = set()
    trial = 0
    for i, ph in enumerate(phases):
        where = f"phase[{i}]"

        def fail(reason: str, sub: str = "", i: int = i, where: str = where) -> ConfigError:
            return loc.error(reason, where, phase=i, sub=sub)

        def sub_fail(sub: str, i: int = i, where: str = where) -> Any:
            return lambda reason: loc.error(reason, where, phase=i, sub=sub)

        if not isinstance(ph, dict):
            raise fail("expected a table: write each phase as [[phase]]")
        kind = _choice(ph.get("kind"), KINDS, sub_fail("kind"))
        phase_name = ph.get("name")
        if not isinstance(phase_name, str) or not phase_name.strip():
            raise fail("every phase needs a name", "name")
        for sub in ph:
            if sub not in {"name", "kind"} | _PHASE_KEYS[kind]:
                allowed = ", ".join(sorted({"name", "kind"} | _PHASE_KEYS[kind]))
                raise fail(f"unknown key for a {kind} phase; known: {allowed}", sub)
        car_default, platform_default = _DEFAULT_MODES[kind]
        car = _choice(ph.get("car", car_default), MODES, sub_fail("car"))
        platform = _choice(ph.get("platform", platform_default), MODES, sub_fail("platform"))
        if kind == "drive" and car != "drive":
            raise fail("a drive phase drives the car", "car")
        if platform == "drive" and car != "drive":
            raise fail("the platform can only drive while the car drives", "platform")
        if kind == "post_exposure" and platform != "park":
            raise fail("after exposure the participant leaves: the platform must park", "platform")
        if kind != "drive":
            if phase_name in names:
                raise fail(f"a phase named {phase_name!r} comes earlier", "name")
            names.add(phase_name)
        base: dict[str, Any] = {"car": car, "platform": platform, "phase": phase_name}
        if kind == "familiarise":
            duration = _number(ph.get("duration_s", 120.0), 0.0, sub_fail("duration_s"))
            if duration <= 0:
                raise fail("familiarisation needs a duration > 0", "duration_s")
            steps.append(Step(len(steps), phase_name, kind, duration_s=duration, **base))
        elif kind == "break":
            duration = _number(ph.get("duration_s", 0.0), 0.0, sub_fail("duration_s"))
            exposed = ph.get("exposed", True)
            if not isinstance(exposed, bool):
                raise fail("expected true or false", "exposed")
            steps.append(Step(len(steps), phase_name, kind, duration_s=duration, exposed=exposed, **base))
        elif kind in ("questionnaire", "post_exposure"):
            default_location = "standing" if kind == "post_exposure" else "seated"
            location = _choice(ph.get("location", default_location), LOCATIONS, sub_fail("location"))
            exposed = ph.get("exposed", kind == "questionnaire")
            if not isinstance(exposed, bool):
                raise fail("expected true or false", "exposed")
            steps.append(Step(len(steps), phase_name, kind, location=location, exposed=exposed, **base))
        else:  # drive
            laps = _whole(ph.get("laps", 1), 1, 100, sub_fail("laps"))
            fms = _number(ph.get("fms_interval_s", 0.0), 0.0, sub_fail("fms_interval_s"))
            if 0 < fms < 10:
                raise fail("ask the FMS at most every 10 s (the scale is validated at once a minute)", "fms_interval_s")
            for _ in range(laps):
                trial += 1
                lap = f"lap {trial}"
                for taken in (lap, f"ssq after {lap}"):
                    if taken in names:
                        raise fail(f"a phase named {taken!r} comes earlier", "name")
                    names.add(taken)
                steps.append(Step(len(steps), lap, "drive", trial=trial, fms_interval_s=fms, **base))
                steps.append(
                    Step(len(steps), f"ssq after {lap}", "questionnaire", "hold", "hold", phase_name, trial=trial)
                )
    posts = [s for s in steps if s.kind == "post_exposure"]
    if len(posts) > 1:
        raise loc.error("at most one post_exposure phase", "phase")
    if posts and posts[0].index != len(steps) - 1:
        raise loc.error("the post_exposure phase comes last: the participant has left the simulator", "phase")
    return Protocol(
        name=name,
        description=description,
        source=source,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
        start_distance=start_distance,
        start_lane=start_lane,
        on_crash=on_crash,
        max_lap_s=max_lap_s,
        max_exposure_s=max_exposure_s,
        steps=tuple(steps),
    )
