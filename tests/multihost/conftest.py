"""Fixtures for the multi-host tests: a box namespace joined by veth, certificates naming its
addresses, and a rig over both. Everything is removed in teardown, on failure too."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.multihost.harness import Link, MultiRig, make_certs, netns_unavailable

_WHY = netns_unavailable()


@pytest.fixture
def link() -> Iterator[Link]:
    if _WHY:
        pytest.skip(f"multi-host tests need network namespaces: {_WHY}")
    made = Link.create()
    try:
        yield made
    finally:
        made.close()


@pytest.fixture
def multirig(link: Link, tmp_path: Path) -> Iterator[MultiRig]:
    rig = MultiRig(link, tmp_path, make_certs(tmp_path / "certs", [link.pc_addr, link.box_addr]))
    try:
        yield rig
    finally:
        rig.close()
