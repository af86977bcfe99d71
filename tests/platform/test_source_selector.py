"""The platform's hot-swap in lockstep: the pure SourceSelector driven frame by frame, no
processes and no timing gate (the timing acceptance run is tests/hotswap).

Each cueing instance sends one command per physics frame (90 Hz), with a pose of its own that
moves slowly; instances sit degrees apart, so a switch that does not crossfade jumps by far more
than the envelope's per-frame rate (30°/s at 90 Hz: 0.33° a frame). The selector is asked for a
command at both write slots of every frame, as the service asks it while the seat follows."""

from __future__ import annotations

import itertools
import math

from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from drivesim.services.platform.kinematics import SeatPose
from drivesim.services.platform.selector import SILENT_NS, SourceSelector

PERIOD_NS = round(1e9 / 90)
SLOT_NS = PERIOD_NS // 2
MAX_STEP = math.radians(30.0) / 90  # the envelope's rate limit, per frame
OFFSET_DEG = {"study": 3.0, "classical": -3.0, "spare": 0.5}  # where each instance's cue sits


def cue(instance: str, frame: int) -> SeatPose:
    """The instance's command for a frame: its own offset plus a slow sway (≈1°/s)."""
    t = frame / 90
    pitch = math.radians(OFFSET_DEG[instance] + 0.5 * math.sin(2 * math.pi * 0.3 * t))
    return SeatPose(pitch, math.radians(0.3 * OFFSET_DEG[instance]), 0.0)


def step_size(a: SeatPose, b: SeatPose) -> float:
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


class Rig:
    """The selector, the instances' streams and what it handed out, frame by frame."""

    def __init__(self, active: str = "study", standby: str = "classical", crossfade_s: float = 1.0) -> None:
        self.sel = SourceSelector(
            active, standby=standby, crossfade_s=crossfade_s, failover_missed_frames=5, command_max_age_s=0.05
        )
        self.frame = 0
        self.now = 0
        self.sending = {"study", "classical"}
        # (frame, pose, followed instance, whether it was a blend): each command handed out
        self.out: list[tuple[int, SeatPose, str, bool]] = []
        self.events: list[str] = []

    def run(self, frames: int) -> None:
        for _ in range(frames):
            self.frame += 1
            self.now = self.frame * PERIOD_NS
            for name in sorted(self.sending):
                self.sel.receive(
                    name, self.frame, cue(name, self.frame), source_stamp_ns=self.now, received_ns=self.now,
                    following=True,
                )  # fmt: skip
            self.sel.physics_frame(self.frame)
            for slot in (0, SLOT_NS):
                self.sel.check_failover(self.now + slot, following=True)
                cmd = self.sel.next_command(self.now + slot, following=True, slot_due=True)
                if cmd is not None:
                    blended = self.sel.crossfade() < 1.0
                    self.out.append((cmd.frame, cmd.pose, self.sel.active, blended))
            self.events += [f"{e.reason}: {e.detail}" for e in self.sel.take_events()]

    def use(self, instance: str) -> None:
        assert self.sel.refusal(instance, self.now) is None
        self.sel.use(instance, self.now, "operator request")

    def vanish(self, instance: str) -> None:
        self.sending.discard(instance)
        self.sel.liveness(instance, False, self.now)

    def largest_step(self) -> float:
        return max(step_size(a[1], b[1]) / max(1, b[0] - a[0]) for a, b in itertools.pairwise(self.out))

    def following(self, instance: str, last: int) -> bool:
        """The last ``last`` commands handed out are exactly ``instance``'s (no blend left)."""
        return all(pose == cue(instance, frame) for frame, pose, _, _ in self.out[-last:])


def test_a_switch_crossfades_without_a_jump() -> None:
    rig = Rig()
    rig.run(90)
    rig.use("classical")
    rig.run(180)
    assert rig.sel.active == "classical" and rig.sel.term == 1
    assert rig.largest_step() <= MAX_STEP, math.degrees(rig.largest_step())
    assert rig.following("classical", 45)
    frames = [f for f, _, _, _ in rig.out]
    assert frames == list(range(1, rig.frame + 1))  # every frame once, in order, across the switch


def test_a_vanished_instance_fails_over_to_the_live_standby_without_a_jump() -> None:
    rig = Rig()
    rig.run(90)
    rig.vanish("study")
    assert rig.sel.active == "classical"
    rig.run(180)
    assert any("failover" in e and "vanished" in e for e in rig.events), rig.events
    assert rig.largest_step() <= MAX_STEP and rig.following("classical", 45)


def test_missed_frames_fail_over_only_when_the_standby_answers_them() -> None:
    rig = Rig()
    rig.run(90)
    rig.sending = set()  # both late together (a busy host): no reason to switch
    rig.run(8)  # physics goes on
    assert rig.sel.active == "study"
    rig.sending = {"study", "classical"}
    rig.run(10)
    rig.sending = {"classical"}  # study stops, the standby answers
    rig.run(4)
    assert rig.sel.active == "study"  # 4 frames missed: not yet
    rig.run(2)
    assert rig.sel.active == "classical"
    assert any("missed 5 frames" in e for e in rig.events), rig.events
    rig.run(180)
    assert rig.largest_step() <= MAX_STEP and rig.following("classical", 45)


def test_a_silent_or_absent_instance_is_refused_by_use_and_by_failover() -> None:
    rig = Rig()
    rig.run(90)
    assert rig.sel.refusal("spare", rig.now) is not None  # never published
    rig.sending = {"study"}  # the standby falls silent, its token still live
    rig.run(round(SILENT_NS / PERIOD_NS) + 2)
    refusal = rig.sel.refusal("classical", rig.now)
    assert refusal is not None and "silent" in refusal
    handed_out = len(rig.out)
    rig.vanish("study")
    assert rig.sel.active == "study"  # nobody to hand over to: the watchdog parks
    assert rig.sel.take_events()[-1].reason == "cueing_lost"
    rig.run(10)
    assert len(rig.out) == handed_out  # nothing more handed out


def test_a_lost_instance_without_a_standby_is_reported_once_until_it_speaks_again() -> None:
    """A vanished token, then the frames it misses, are one loss: one ``cueing_lost``. Once it
    speaks again and catches up, a new loss is reported again."""
    rig = Rig(standby="")
    rig.run(90)
    rig.vanish("study")
    rig.run(30)  # the missed frames pile up past failover_missed_frames
    assert [e for e in rig.events if e.startswith("cueing_lost")] == ["cueing_lost: cueing/study vanished"]
    rig.sel.liveness("study", True, rig.now)
    rig.sending.add("study")
    rig.run(10)
    rig.sending.discard("study")  # stops again, token still live: a new loss, by missed frames
    rig.run(10)
    lost = [e for e in rig.events if e.startswith("cueing_lost")]
    assert len(lost) == 2 and "missed" in lost[1], lost


def test_made_up_instances_far_ahead_neither_fail_over_nor_report_a_loss() -> None:
    """Under the flood: a command on a made-up instance's key with frame 2**63 - 1 made the
    physics frame look that far on, so the followed instance 'missed' it all and failed over.
    Neither a first frame far ahead nor any frame of a name that is neither followed nor standby
    moves the physics frame."""
    rig = Rig()
    rig.run(90)
    now = rig.now
    for k, (name, frame) in enumerate(
        [("ghost", 2**63 - 1), ("ghost2", rig.frame + 800), ("ghost2", rig.frame + 1600)]
    ):
        rig.sel.receive(name, frame, cue("spare", 0), source_stamp_ns=now, received_ns=now + k, following=True)
    assert rig.sel.latest_physics_frame == rig.frame
    rig.run(90)
    assert rig.sel.active == "study" and rig.sel.term == 0, rig.events
    assert not [e for e in rig.events if "lost" in e or "failover" in e], rig.events
    assert rig.sel.counters.snapshot()["commands_frame_jump"] >= 1


def test_an_instance_that_comes_back_never_takes_control() -> None:
    rig = Rig()
    rig.run(90)
    rig.vanish("study")
    rig.run(30)
    rig.sel.liveness("study", True, rig.now)  # back, and sending newer frames than ever
    rig.sending.add("study")
    rig.run(270)
    assert rig.sel.active == "classical" and rig.sel.term == 1
    assert all(active == "classical" for _, _, active, _ in rig.out[90:])
    assert rig.following("classical", 180)


def test_a_switch_during_a_crossfade_fades_on_from_where_the_seat_is_heading() -> None:
    rig = Rig()
    rig.run(90)
    rig.use("classical")
    rig.run(40)  # under half way
    assert 0.0 < rig.sel.crossfade() < 1.0
    rig.use("study")  # back, mid-fade
    rig.run(180)
    assert rig.sel.active == "study" and rig.sel.term == 2
    assert rig.largest_step() <= MAX_STEP, math.degrees(rig.largest_step())
    assert rig.following("study", 45)


# -- a switch between streams far apart, with arrival jitter ------------------------------------


@settings(max_examples=120, deadline=None)
@given(
    apart_deg=st.floats(1.0, 8.0),
    crossfade_s=st.sampled_from([0.1, 0.25, 1.0]),
    switch_slot=st.integers(0, 1),
    delays=st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=60, max_size=60),
)
def test_a_switch_starts_at_the_outgoing_streams_rate_whatever_the_arrival_order(
    apart_deg: float, crossfade_s: float, switch_slot: int, delays: list[tuple[int, int]]
) -> None:
    """Two streams ``apart_deg`` apart whose frames each come 0 to 3 half-periods late (in order
    per stream), the switch at either slot of a frame: the first command after the switch moves
    no more than the streams themselves do plus the smoothstep's first frame of the gap, and no
    command during the fade more than that plus the fade's steepest frame (1.5 x gap / frames).
    A linear fade on the wall clock stepped by the time the first frame waited (x the gap), and
    an outgoing stream one frame late was held, then caught up two frames in one."""

    def stream(name: str, frame: int) -> SeatPose:
        offset = apart_deg / 2 if name == "study" else -apart_deg / 2
        t = frame / 90
        sway = 3.0 * math.sin(2 * math.pi * 0.5 * t)  # up to 9.4 °/s, as a cue moves in a turn
        return SeatPose(math.radians(offset + sway), math.radians(offset / 3), 0.0)

    sel = SourceSelector("study", standby="classical", crossfade_s=crossfade_s, command_max_age_s=0.05)
    avail: dict[str, list[int]] = {"study": [], "classical": []}  # slot index at which frame k arrives
    delays = delays + [(0, 0)] * (round(crossfade_s * 90) + 10)  # then on time, past the fade's end
    for k, (d_study, d_classical) in enumerate(delays):
        for name, d in (("study", d_study), ("classical", d_classical)):
            avail[name].append(max(avail[name][-1] if avail[name] else 0, 2 * k + d))
    out: list[tuple[int, SeatPose]] = []
    switched_after = -1  # commands handed out before the switch
    switch_at = 2 * 40 + switch_slot
    for slot in range(2 * len(delays)):
        now = slot * SLOT_NS
        for name in ("study", "classical"):
            for k, at in enumerate(avail[name]):
                if at == slot:
                    sel.receive(name, k, stream(name, k), source_stamp_ns=now, received_ns=now, following=True)
        if slot == switch_at:
            assert sel.refusal("classical", now) is None
            sel.use("classical", now, "operator request")
            switched_after = len(out)
        cmd = sel.next_command(now, following=True, slot_due=True)
        if cmd is not None:
            out.append((cmd.frame, cmd.pose))
    own = max(
        step_size(stream(name, k), stream(name, k + 1)) for name in ("study", "classical") for k in range(len(delays))
    )
    gap = math.radians(apart_deg) * 1.05  # the streams' distance (the roll offset is smaller)
    frames = sel.fade_frames()
    first = 1 / frames
    slack = math.radians(0.03)  # a carried-on frame's error: the sway's curvature over two frames
    steps = [(b[0] - a[0], step_size(a[1], b[1])) for a, b in itertools.pairwise(out)]
    n, first_step = steps[switched_after - 1]
    assert first_step / n <= own + gap * first * first * (3 - 2 * first) + slack, math.degrees(first_step / n)
    for n, step in steps:
        assert step / n <= own + gap * 1.5 / frames + slack, math.degrees(step / n)
    # Each blend is of the two streams' cues for the same frame (within a carried-on frame's error).
    f0 = out[switched_after - 1][0]
    for f, pose in out[switched_after:]:
        p = min(1.0, (f - f0) / frames)
        w = p * p * (3 - 2 * p)
        a, b = stream("study", f), stream("classical", f)
        assert step_size(pose, SeatPose(*(x + w * (y - x) for x, y in zip(a, b, strict=True)))) <= slack, (f, w)
    assert [f for f, _ in out] == sorted({f for f, _ in out})  # each frame once, in order
    assert sel.crossfade() == 1.0 and out[-1][1] == stream("classical", out[-1][0])


# -- random sequences of the same events -------------------------------------------------------

INSTANCES = ("study", "classical", "spare")


class SelectorMachine(RuleBasedStateMachine):
    """Random frames, silences, vanishings, returns and switches. After every step: no command
    handed out jumps by more than the per-frame rate limit, and outside a crossfade every one is
    exactly the followed instance's; who is followed changes only by ``use`` or by a failover to
    the standby, which must then have been followable, after the followed one vanished or lagged."""

    @initialize(standby=st.sampled_from(INSTANCES))
    def setup(self, standby: str) -> None:
        self.rig = Rig(active="study", standby=standby)
        self.rig.sending = {"study", "classical"}
        self.alive = dict.fromkeys(INSTANCES, True)
        self.heard: dict[str, int] = {}  # last time each instance sent
        self.sent: dict[str, int] = {}  # last frame each instance sent
        self.rig.run(10)
        self._note_sent()
        self.checked = 0  # commands handed out that the invariant has seen

    def _note_sent(self) -> None:
        for name in self.rig.sending:
            self.heard[name], self.sent[name] = self.rig.now, self.rig.frame

    def _followable(self, name: str) -> bool:
        return self.alive[name] and name in self.heard and self.rig.now - self.heard[name] <= SILENT_NS

    def _failover_target(self) -> set[str]:
        standby = self.rig.sel.standby
        return {standby} if standby != self.rig.sel.active and self._followable(standby) else set()

    def _check_switch(self, before: str, allowed: set[str]) -> None:
        after = self.rig.sel.active
        assert after == before or after in allowed, (before, after, allowed, self.rig.events[-3:])

    @rule(frames=st.integers(1, 20), senders=st.sets(st.sampled_from(INSTANCES)))
    def frames(self, frames: int, senders: set[str]) -> None:
        rig = self.rig
        rig.sending = {s for s in senders if self.alive[s]}
        before = rig.sel.active
        lagging = before not in rig.sending
        standby = rig.sel.standby
        for _ in range(frames):
            # A failover on missed frames may happen in this frame, to a standby followable by
            # then (heard lately, or sending in this very frame).
            allowed = self._failover_target() | ({standby} if standby in rig.sending and standby != before else set())
            rig.run(1)
            self._note_sent()
            if rig.sel.active != before:
                break
        if rig.sel.active != before:
            assert lagging, "switched away from an instance that kept sending"
        self._check_switch(before, allowed)

    @rule(name=st.sampled_from(INSTANCES))
    def vanish(self, name: str) -> None:
        before, allowed = self.rig.sel.active, self._failover_target() if name == self.rig.sel.active else set()
        self.alive[name] = False
        self.rig.vanish(name)
        self._check_switch(before, allowed)

    @rule(name=st.sampled_from(INSTANCES))
    def come_back(self, name: str) -> None:
        before = self.rig.sel.active
        self.alive[name] = True
        self.rig.sel.liveness(name, True, self.rig.now)
        self._check_switch(before, set())  # coming back never takes control

    @rule(name=st.sampled_from(INSTANCES))
    def use(self, name: str) -> None:
        rig = self.rig
        refusal = rig.sel.refusal(name, rig.now)
        assert (refusal is None) == self._followable(name), (name, refusal)
        if refusal is None:
            rig.sel.use(name, rig.now, "operator request")
            assert rig.sel.active == name

    @invariant()
    def no_jump_and_only_the_followed_instance(self) -> None:
        out = self.rig.out
        for k in range(max(1, self.checked), len(out)):
            (f0, p0, _, _), (f1, p1, active, blended) = out[k - 1], out[k]
            assert step_size(p0, p1) <= MAX_STEP * max(1, f1 - f0) + 1e-12, (f0, f1, math.degrees(step_size(p0, p1)))
            assert blended or p1 == cue(active, f1), (f1, active)  # outside a crossfade: exactly its cue
        self.checked = len(out)


SelectorMachine.TestCase.settings = settings(max_examples=80, stateful_step_count=20, deadline=None)
test_selector_state_machine = SelectorMachine.TestCase
