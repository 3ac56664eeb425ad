"""pytest plugin, loaded through the ``pytest11`` entry point: the ``virtual_time`` fixture."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from .testing import VirtualTime


@pytest.fixture
def virtual_time() -> Iterator[VirtualTime]:
    """A fresh virtual clock and master timer; pass ``virtual_time.scheduler(...)`` kwargs."""
    from .testing import VirtualTime

    vt = VirtualTime()
    yield vt
    vt.close()
