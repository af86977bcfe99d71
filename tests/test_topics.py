"""The topic registry: one consistent table that code, recorder and docs read."""

from __future__ import annotations

import pytest

from drivesim.common.messages import MESSAGE_TYPES
from drivesim.common.topics import TOPICS, Congestion, Kind, Priority, find, topic


def test_names_and_keys_are_unique() -> None:
    assert len({t.name for t in TOPICS}) == len(TOPICS)
    assert len({t.key for t in TOPICS}) == len(TOPICS)


def test_keys_and_patterns() -> None:
    cmd = topic("platform_command")
    assert cmd.key_for("lab", instance="study") == "drivesim/lab/cueing/study/command"
    assert cmd.pattern("lab") == "drivesim/lab/cueing/*/command"
    assert cmd.match("lab", "drivesim/lab/cueing/classical/command") == {"instance": "classical"}
    assert cmd.match("lab", "drivesim/other/cueing/classical/command") is None
    assert topic("vehicle_state").key_for("default") == "drivesim/default/physics/state"
    assert find("default", "drivesim/default/status/physics/main") is topic("status")
    assert find("default", "drivesim/default/unknown/key") is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a b", "x?y"])
def test_names_that_would_break_the_key_layout_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="must be letters"):
        topic("platform_command").key_for("lab", instance=bad)
    with pytest.raises(ValueError):
        topic("vehicle_state").key_for(bad)


def test_every_message_type_has_a_topic_and_every_topic_a_known_type() -> None:
    used = {t.msg_type for t in TOPICS if t.msg_type} | {t.request_type for t in TOPICS if t.request_type}
    assert used == set(MESSAGE_TYPES)
    for t in TOPICS:
        assert (t.msg_type is None) == (t.kind is Kind.LIVELINESS)


def test_qos_rules_from_the_zenoh_measurements() -> None:
    for t in TOPICS:
        if t.qos.priority is Priority.REAL_TIME:
            # Nothing blocking may share the real-time priority.
            assert t.qos.congestion is Congestion.DROP, t.name
        elif t.recorded and t.kind is Kind.PUB:
            # Recorded streams must not lose bursts (the platform puts its state from a thread
            # of its own, so its watchdog loop never waits on a cut link).
            assert t.qos.congestion is Congestion.BLOCK, t.name
    # Nothing uses REAL_TIME: every frame-path key is recorded, so it blocks (see topics.py).
    assert [t.name for t in TOPICS if t.qos.priority is Priority.REAL_TIME] == []
    assert topic("platform_command").qos.priority is Priority.INTERACTIVE_HIGH
