"""The study track: a data format, a builder and fast geometric queries.

The study (Pak & Maoz) drove a closed 4-lane highway with 9 turns of 100 m radius, one for each
combination of {30°, 60°, 90°} × {incline, decline, plateau}. It gives no grades, straight lengths,
lane widths or transition curves, so the shipped file ``tracks/study_highway.toml`` chooses plausible
highway values and says so:

* lanes 3.6 m (inside the 3.5–3.75 m band), 4 lanes all in the driving direction (a one-way loop;
  lane 0 is the left lane, where the study's participants were told to drive), 1.0 m left shoulder,
  2.5 m right shoulder, a barrier 0.5 m beyond each paved edge;
* grades of ±4.5 %, reached through parabolic vertical curves (the grade changes linearly with
  distance, so height and grade are continuous and the grade rate is bounded; no vertical jolt);
  an incline or decline turn holds its full grade over the whole turn; a plateau turn is flat;
* horizontal alignment: straights, short clothoid (Euler spiral) transitions and 100 m circular
  arcs. The clothoids ramp curvature linearly, so steady driving sees lateral acceleration rise
  smoothly instead of stepping when entering an arc (a bare straight-to-arc joint would step the
  lateral acceleration, which the motion cueing would pass to the platform as a jolt); they are
  short (``transition_length``, 9 m) so that every turn is at the paper's 100 m for ≥ 80 % of its
  heading change. The stated turn angle is the total heading change of clothoid + arc + clothoid;
  :meth:`Track.turn_table` (``python -m drivesim.common.world.track``) prints each turn's
  arc at 100 m, transitions and grade;
* the lap length: the paper gives none. The straights are sized so that the scripted driver's lap
  takes the paper's mean lap time (3.44 min; 4934.5 m); see the data file;
* two straights are marked ``closing``: the builder solves their lengths so the loop closes exactly
  in position; heading closes because the signed turn angles sum to 360°, elevation closes because
  each incline turn has a decline twin of the same angle and hence the same length.

Distances ``s`` are horizontal (plan-view) arc lengths along the centreline (the road-design
convention); at 4.5 % the 3-D length differs by 0.1 %. Heading is measured counter-clockwise from
+x (east), curvature is positive for left turns, lateral offsets are positive to the left, grade is
dz/ds (positive uphill in the driving direction). The road has no banking.

Geometry is sampled once at build time (≈0.5 m spacing) into plain-float tables; queries
interpolate with the exact polynomial form of each quantity between samples, so they cost a few
microseconds and need no numpy in the step path.
"""

from __future__ import annotations

import bisect
import math
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from drivesim.common.config import ConfigError

TRACKS_DIR = Path(__file__).with_name("tracks")
STUDY_TRACK_FILE = TRACKS_DIR / "study_highway.toml"

_SLOPES = {"incline": 1.0, "decline": -1.0, "plateau": 0.0}
_DIRECTIONS = {"left": 1.0, "right": -1.0}
# Gauss–Legendre nodes/weights on [0, 1] for integrating position from heading.
_GL_A = math.sqrt(3 / 7 + 2 / 7 * math.sqrt(6 / 5)) / 2
_GL_B = math.sqrt(3 / 7 - 2 / 7 * math.sqrt(6 / 5)) / 2
_GL_NODES = (0.5 - _GL_A, 0.5 - _GL_B, 0.5 + _GL_B, 0.5 + _GL_A)
_GL_W_OUTER = (18 - math.sqrt(30)) / 72
_GL_W_INNER = (18 + math.sqrt(30)) / 72
_GL_WEIGHTS = (_GL_W_OUTER, _GL_W_INNER, _GL_W_INNER, _GL_W_OUTER)


class TrackSpecError(ValueError):
    """The track description is invalid; the message says which field and why."""


@dataclass(frozen=True, slots=True)
class CentrelinePoint:
    """The centreline at distance ``s``."""

    s: float
    x: float
    y: float
    z: float
    heading: float
    grade: float
    curvature: float


@dataclass(slots=True)
class RoadPosition:
    """A world position expressed in road coordinates. Read-only by convention, not frozen: the
    physics projects the car every frame, and a frozen dataclass's construction costs 3x."""

    s: float
    lateral_offset: float  # m, positive left of the centreline
    lane: int  # 0..lane_count-1 counting from the left lane; -1 when not inside a lane
    on_road: bool  # inside the paved width (lanes + shoulders)
    z: float  # road height under the position
    grade: float  # dz/d(travelled distance) along the road direction at that offset
    heading: float  # road heading at s
    curvature: float  # centreline curvature at s


@dataclass(frozen=True, slots=True)
class TurnSpec:
    angle_deg: float
    direction: str
    slope: str


@dataclass(frozen=True, slots=True)
class TurnRow:
    """One turn as built: what the per-turn table shows (``python -m drivesim.common.world.track``)."""

    number: int  # 1.. in driving order
    angle_deg: float  # total heading change, clothoids included
    direction: str
    slope: str
    start_s: float  # where its entry transition begins, m from the line
    arc_m: float  # length driven at exactly turn_radius
    transition_m: float  # length of each of the two clothoids
    share_at_radius: float  # fraction of the heading change made at turn_radius
    grade_percent: float  # held through the whole turn (+ uphill)


@dataclass(frozen=True, slots=True)
class _Piece:
    """A primitive with linearly varying curvature (straight, clothoid or arc)."""

    length: float
    k0: float
    k1: float


class Track:
    """A closed road built from a spec dict (see ``tracks/study_highway.toml``)."""

    def __init__(self, spec: dict[str, Any]) -> None:
        road = _table(spec, "road")
        self.name = str(spec.get("name", "track"))
        self.lane_width = _number(road, "lane_width", 3.0, 4.0)
        self.lane_count = int(_number(road, "lane_count", 1, 8))
        self.shoulder_left = _number(road, "shoulder_left", 0.0, 5.0)
        self.shoulder_right = _number(road, "shoulder_right", 0.0, 5.0)
        self.barrier_offset = _number(road, "barrier_offset", 0.0, 10.0)
        half = self.lane_count * self.lane_width / 2
        self.paved_left = half + self.shoulder_left
        self.paved_right = -(half + self.shoulder_right)
        self.barrier_left = self.paved_left + self.barrier_offset
        self.barrier_right = self.paved_right - self.barrier_offset

        geo = _table(spec, "geometry")
        self.turn_radius = _number(geo, "turn_radius", 20.0, 5000.0)
        self.transition_length = _number(geo, "transition_length", 0.0, 500.0)
        self.grade = _number(geo, "grade_percent", 0.0, 12.0) / 100.0
        self.vertical_curve_length = _number(geo, "vertical_curve_length", 1.0, 1000.0)
        sample_spacing = _number(geo, "sample_spacing", 0.05, 5.0)
        min_straight = _number(geo, "min_straight", 0.0, 5000.0)

        segments = spec.get("segment")
        if not isinstance(segments, list) or not segments:
            raise TrackSpecError("track needs a non-empty [[segment]] list")
        kinds: list[str] = []
        lengths: list[float] = []
        closing: list[int] = []
        self.turns: list[TurnSpec] = []
        turn_of_segment: dict[int, TurnSpec] = {}
        for i, seg in enumerate(segments):
            kind = seg.get("kind")
            if kind == "straight":
                lengths.append(_number(seg, "length", 0.0, 1e5, where=f"segment {i}"))
                if seg.get("closing", False):
                    closing.append(i)
            elif kind == "turn":
                angle = _number(seg, "angle_deg", 1.0, 180.0, where=f"segment {i}")
                direction = seg.get("direction")
                slope = seg.get("slope")
                if direction not in _DIRECTIONS:
                    raise TrackSpecError(f"segment {i}: direction must be 'left' or 'right', got {direction!r}")
                if slope not in _SLOPES:
                    raise TrackSpecError(f"segment {i}: slope must be incline, decline or plateau, got {slope!r}")
                turn = TurnSpec(angle, str(direction), str(slope))
                self.turns.append(turn)
                turn_of_segment[i] = turn
                lengths.append(0.0)
            else:
                raise TrackSpecError(f"segment {i}: kind must be 'straight' or 'turn', got {kind!r}")
            kinds.append(str(kind))
        if kinds[0] != "straight" or kinds[-1] != "straight":
            raise TrackSpecError("the first and last segments must be straights (the start line lies between)")
        if len(closing) != 2:
            raise TrackSpecError(f"exactly two straights must be marked closing = true, found {len(closing)}")
        net = sum(t.angle_deg * _DIRECTIONS[t.direction] for t in self.turns)
        if abs(abs(net) - 360.0) > 1e-9:
            raise TrackSpecError(f"signed turn angles must sum to ±360° for the loop to close, got {net}°")

        def turn_pieces(turn: TurnSpec) -> list[_Piece]:
            k = _DIRECTIONS[turn.direction] / self.turn_radius
            angle = math.radians(turn.angle_deg)
            lt = self.transition_length
            arc_angle = angle - lt / self.turn_radius  # two clothoids of lt/(2R) each
            if arc_angle < 0:
                raise TrackSpecError(
                    f"a {turn.angle_deg}° turn is too short for {lt} m transitions at R={self.turn_radius} m"
                )
            pieces = [_Piece(lt, 0.0, k), _Piece(arc_angle * self.turn_radius, k, k), _Piece(lt, k, 0.0)]
            return [p for p in pieces if p.length > 0]

        def layout(straight_lengths: list[float]) -> list[tuple[int, _Piece]]:
            out: list[tuple[int, _Piece]] = []
            for i, kind in enumerate(kinds):
                if kind == "straight":
                    out.append((i, _Piece(straight_lengths[i], 0.0, 0.0)))
                else:
                    out.extend((i, p) for p in turn_pieces(turn_of_segment[i]))
            return out

        # Closing: the end point is affine in the closing straights' lengths (their headings do
        # not depend on any length), so solve a 2×2 linear system.
        trial = list(lengths)
        for i in closing:
            trial[i] = 0.0
        end, headings = _integrate_pieces(layout(trial))
        (ha, hb) = (headings[closing[0]], headings[closing[1]])
        det = math.cos(ha) * math.sin(hb) - math.sin(ha) * math.cos(hb)
        if abs(det) < 0.1:
            raise TrackSpecError("the two closing straights are (nearly) parallel; pick non-parallel ones")
        la = (-end[0] * math.sin(hb) + end[1] * math.cos(hb)) / det
        lb = (-math.cos(ha) * end[1] + math.sin(ha) * end[0]) / det
        for i, solved in zip(closing, (la, lb), strict=True):
            if solved < min_straight:
                raise TrackSpecError(
                    f"closing straight (segment {i}) solves to {solved:.1f} m < min_straight "
                    f"{min_straight} m; adjust the other straights"
                )
            lengths[i] = solved
        for i, kind in enumerate(kinds):
            if kind == "straight" and lengths[i] < min_straight and i not in (0, len(kinds) - 1):
                raise TrackSpecError(f"segment {i}: straight of {lengths[i]} m is below min_straight")
        self.straight_lengths = [lengths[i] for i, k in enumerate(kinds) if k == "straight"]

        pieces = layout(lengths)
        # Piece tables: start distance, length, curvature at both ends, start heading.
        self._piece_start: list[float] = []
        self._piece_len: list[float] = []
        self._piece_k0: list[float] = []
        self._piece_k1: list[float] = []
        self._piece_h0: list[float] = []
        s = 0.0
        h = 0.0
        spans: dict[int, list[float]] = {}
        for seg_index, p in pieces:
            self._piece_start.append(s)
            self._piece_len.append(p.length)
            self._piece_k0.append(p.k0)
            self._piece_k1.append(p.k1)
            self._piece_h0.append(h)
            if seg_index in turn_of_segment:
                spans.setdefault(seg_index, [s, s])[1] = s + p.length
            h += p.length * (p.k0 + p.k1) / 2
            s += p.length
        self.length = s
        # (start s, end s, turn) per turn, in driving order; clothoids count as part of the turn.
        self.turn_intervals = [(spans[i][0], spans[i][1], turn_of_segment[i]) for i in sorted(spans)]
        self.turn_rows = [self._turn_row(n, *iv) for n, iv in enumerate(self.turn_intervals, start=1)]

        # Grade knots: ramp over the vertical curve before the turn, hold through it, ramp after.
        lv = self.vertical_curve_length
        knots: list[tuple[float, float]] = [(0.0, 0.0)]
        for start, end_s, turn in self.turn_intervals:
            g = _SLOPES[turn.slope] * self.grade
            if g == 0.0:
                continue
            for ks, kg in ((start - lv, 0.0), (start, g), (end_s, g), (end_s + lv, 0.0)):
                if ks < knots[-1][0] - 1e-9:
                    raise TrackSpecError(
                        f"vertical curves overlap near s={ks:.1f} m: lengthen the straights or shorten "
                        f"vertical_curve_length"
                    )
                knots.append((ks, kg))
        if knots[-1][0] > self.length:
            raise TrackSpecError("the last vertical curve runs past the end of the lap")
        knots.append((self.length, 0.0))
        self._grade_knot_s = [k[0] for k in knots]
        self._grade_knot_g = [k[1] for k in knots]
        self._grade_knot_z = [0.0]
        for j in range(1, len(knots)):
            ds = knots[j][0] - knots[j - 1][0]
            self._grade_knot_z.append(self._grade_knot_z[-1] + ds * (knots[j][1] + knots[j - 1][1]) / 2)

        self._sample(sample_spacing)

    def _turn_row(self, number: int, start: float, end: float, turn: TurnSpec) -> TurnRow:
        lt = min(self.transition_length, (end - start) / 2)
        arc = end - start - 2 * lt
        angle = math.radians(turn.angle_deg)
        return TurnRow(
            number=number,
            angle_deg=turn.angle_deg,
            direction=turn.direction,
            slope=turn.slope,
            start_s=start,
            arc_m=arc,
            transition_m=lt,
            share_at_radius=arc / self.turn_radius / angle,
            grade_percent=100.0 * _SLOPES[turn.slope] * self.grade,
        )

    def turn_table(self) -> str:
        """The per-turn table and the lap's make-up, as Markdown."""
        r = self.turn_radius
        lines = [
            f"Track `{self.name}`: lap {self.length:.1f} m, {len(self.turns)} turns at R = {r:g} m, "
            f"transitions {self.transition_length:g} m, straights "
            + ", ".join(f"{x:.0f}" for x in self.straight_lengths)
            + " m",
            "",
            f"| turn | angle | direction | slope | from s (m) | arc at {r:g} m (m) | transition (m, each end) "
            f"| heading change at {r:g} m | grade |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for t in self.turn_rows:
            lines.append(
                f"| {t.number} | {t.angle_deg:g}° | {t.direction} | {t.slope} | {t.start_s:.0f} | {t.arc_m:.1f} "
                f"| {t.transition_m:g} | {100 * t.share_at_radius:.1f} % | {t.grade_percent:+.1f} % |"
            )
        return "\n".join(lines)

    # ----- build-time evaluation (exact, used to fill the tables) -----

    def _exact_heading_curvature(self, s: float) -> tuple[float, float]:
        j = max(0, bisect.bisect_right(self._piece_start, s) - 1)
        u = s - self._piece_start[j]
        length = self._piece_len[j]
        k0 = self._piece_k0[j]
        dk = (self._piece_k1[j] - k0) / length if length > 0 else 0.0
        return self._piece_h0[j] + k0 * u + dk * u * u / 2, k0 + dk * u

    def _exact_z_grade(self, s: float) -> tuple[float, float]:
        j = min(max(0, bisect.bisect_right(self._grade_knot_s, s) - 1), len(self._grade_knot_s) - 2)
        s0 = self._grade_knot_s[j]
        ds = self._grade_knot_s[j + 1] - s0
        g0 = self._grade_knot_g[j]
        dg = (self._grade_knot_g[j + 1] - g0) / ds if ds > 0 else 0.0
        u = s - s0
        return self._grade_knot_z[j] + g0 * u + dg * u * u / 2, g0 + dg * u

    def _sample(self, spacing: float) -> None:
        n = max(8, math.ceil(self.length / spacing))
        ds = self.length / n
        self.sample_spacing = ds
        xs, ys, hs, ks, zs, gs = [0.0], [0.0], [], [], [], []
        for i in range(n + 1):
            s = i * ds
            h, k = self._exact_heading_curvature(s)
            z, g = self._exact_z_grade(s)
            hs.append(h)
            ks.append(k)
            zs.append(z)
            gs.append(g)
            if i > 0:
                sx = sy = 0.0
                for node, w in zip(_GL_NODES, _GL_WEIGHTS, strict=True):
                    hh, _ = self._exact_heading_curvature((i - 1 + node) * ds)
                    sx += w * math.cos(hh)
                    sy += w * math.sin(hh)
                xs.append(xs[-1] + sx * ds)
                ys.append(ys[-1] + sy * ds)
        self._n = n
        self._xs, self._ys, self._hs, self._ks, self._zs, self._gs = xs, ys, hs, ks, zs, gs
        self._np_x = np.asarray(xs[:-1])
        self._np_y = np.asarray(ys[:-1])

    # ----- queries -----

    def samples(self) -> dict[str, np.ndarray]:
        """The sampled tables (one row per sample, including the closing sample at s = length)."""
        return {
            "s": np.arange(self._n + 1) * self.sample_spacing,
            "x": np.asarray(self._xs),
            "y": np.asarray(self._ys),
            "z": np.asarray(self._zs),
            "heading": np.asarray(self._hs),
            "grade": np.asarray(self._gs),
            "curvature": np.asarray(self._ks),
        }

    def at(self, s: float) -> CentrelinePoint:
        """Centreline at distance ``s`` (wrapped onto the lap)."""
        return CentrelinePoint(*self._at(s))

    def _at(self, s: float) -> tuple[float, float, float, float, float, float, float]:
        """:meth:`at` as a plain tuple (s, x, y, z, heading, grade, curvature): the projection's
        Newton steps call it several times a frame, and building the frozen point cost more
        than the arithmetic."""
        s = s % self.length
        ds = self.sample_spacing
        i = min(int(s / ds), self._n - 1)
        u = s - i * ds
        ks, hs, gs = self._ks, self._hs, self._gs
        k0 = ks[i]
        dk = (ks[i + 1] - k0) / ds
        h0 = hs[i]
        chord_heading = h0 + k0 * u / 2 + dk * u * u / 6
        g0 = gs[i]
        dg = (gs[i + 1] - g0) / ds
        return (
            s,
            self._xs[i] + u * math.cos(chord_heading),
            self._ys[i] + u * math.sin(chord_heading),
            self._zs[i] + g0 * u + dg * u * u / 2,
            h0 + k0 * u + dk * u * u / 2,
            g0 + dg * u,
            k0 + dk * u,
        )

    def point(self, s: float, lateral_offset: float) -> tuple[float, float]:
        """World (x, y) at distance ``s`` and a lateral offset (positive left)."""
        _, x, y, _, heading, _, _ = self._at(s)
        return x - lateral_offset * math.sin(heading), y + lateral_offset * math.cos(heading)

    def lane_centre_offset(self, lane: int) -> float:
        """Lateral offset of a lane's centre; lane 0 is the left lane."""
        if not 0 <= lane < self.lane_count:
            raise ValueError(f"lane must be 0..{self.lane_count - 1}, got {lane}")
        return (self.lane_count / 2 - 0.5 - lane) * self.lane_width

    def lane_of(self, lateral_offset: float) -> int:
        """Lane index containing a lateral offset, counted from the left; -1 outside the lanes."""
        pos = (self.lane_count / 2 * self.lane_width - lateral_offset) / self.lane_width
        return int(pos) if 0.0 <= pos < self.lane_count else -1

    def nearest_s(self, x: float, y: float) -> float:
        """Distance of the nearest sample (global search; for start-up without a hint)."""
        d2 = (self._np_x - x) ** 2 + (self._np_y - y) ** 2
        return float(np.argmin(d2)) * self.sample_spacing

    def project(self, x: float, y: float, hint_s: float | None = None) -> RoadPosition:
        """Road coordinates of a world position. ``hint_s`` (e.g. last frame's s) makes it local."""
        s = self.nearest_s(x, y) if hint_s is None else hint_s % self.length
        cs, cx, cy, cz, c_heading, c_grade, c_kappa = self._at(s)
        cos, sin = math.cos, math.sin
        for attempt in range(2):
            for _ in range(8):
                ch, sh = cos(c_heading), sin(c_heading)
                dx, dy = x - cx, y - cy
                along = dx * ch + dy * sh
                lateral = -dx * sh + dy * ch
                if abs(along) < 1e-7:
                    break
                # Newton on (p - c(s))·t(s) = 0; d/ds = -(1 - κ·e).
                denom = max(1.0 - c_kappa * lateral, 0.2)
                cs, cx, cy, cz, c_heading, c_grade, c_kappa = self._at(cs + along / denom)
            if abs(along) < 1e-3 or attempt == 1:
                break
            # The hint was too far off: search globally.
            cs, cx, cy, cz, c_heading, c_grade, c_kappa = self._at(self.nearest_s(x, y))
        ch, sh = cos(c_heading), sin(c_heading)
        lateral = -(x - cx) * sh + (y - cy) * ch
        scale = max(1.0 - c_kappa * lateral, 0.2)
        return RoadPosition(
            s=cs,
            lateral_offset=lateral,
            lane=self.lane_of(lateral),
            on_road=self.paved_right <= lateral <= self.paved_left,
            z=cz,
            grade=c_grade / scale,
            heading=c_heading,
            curvature=c_kappa,
        )


def _integrate_pieces(pieces: list[tuple[int, _Piece]]) -> tuple[tuple[float, float], dict[int, float]]:
    """End point of a chain of pieces starting at the origin heading east, and each segment's
    start heading (straights keep it)."""
    x = y = h = 0.0
    headings: dict[int, float] = {}
    for seg_index, p in pieces:
        headings.setdefault(seg_index, h)
        n = max(1, math.ceil(p.length / 0.5))
        step = p.length / n
        dk = (p.k1 - p.k0) / p.length if p.length > 0 else 0.0
        for j in range(n):
            for node, w in zip(_GL_NODES, _GL_WEIGHTS, strict=True):
                u = (j + node) * step
                hh = h + p.k0 * u + dk * u * u / 2
                x += w * step * math.cos(hh)
                y += w * step * math.sin(hh)
        h += p.length * (p.k0 + p.k1) / 2
    return (x, y), headings


def _table(spec: dict[str, Any], key: str) -> dict[str, Any]:
    value = spec.get(key)
    if not isinstance(value, dict):
        raise TrackSpecError(f"track needs a [{key}] table")
    return value


def _number(table: dict[str, Any], key: str, lo: float, hi: float, where: str = "") -> float:
    prefix = f"{where}: " if where else ""
    if key not in table:
        raise TrackSpecError(f"{prefix}missing '{key}'")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TrackSpecError(f"{prefix}'{key}' must be a number, got {value!r}")
    if not (lo <= float(value) <= hi) or not math.isfinite(float(value)):
        raise TrackSpecError(f"{prefix}'{key}' = {value} is outside [{lo}, {hi}]")
    return float(value)


def load_track(path: str | Path) -> Track:
    """Build a track from a TOML file."""
    with open(path, "rb") as f:
        return Track(tomllib.load(f))


@lru_cache(maxsize=1)
def study_track() -> Track:
    """The study's highway loop (shipped data file; built once per process)."""
    return load_track(STUDY_TRACK_FILE)


def track_for(path: str) -> Track:
    """The track a ``track`` parameter names: a TOML file, or '' for the study's highway."""
    if not path:
        return study_track()
    try:
        return load_track(path)
    except (OSError, TrackSpecError) as exc:
        raise ConfigError(f"cannot load the track: {exc}", "track") from None


def main(argv: list[str] | None = None) -> int:
    """``python -m drivesim.common.world.track [FILE.toml]``: print a track's per-turn table."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    try:
        track = load_track(args[0]) if args else study_track()
    except (OSError, TrackSpecError) as exc:
        print(f"cannot load the track: {exc}", file=sys.stderr)
        return 2
    print(track.turn_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
