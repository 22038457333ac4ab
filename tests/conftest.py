"""Suite-wide collection order: the longest tests start first.

pytest-xdist hands tests to its workers in collection order. A minutes-long test collected
late starts when the other worker has little left and runs on alone at the end; started first,
it runs beside the many short ones. Tests marked `slow(expected_s=...)` go first, longest
first; the rest keep their order."""

from __future__ import annotations

import pytest


def _expected_seconds(item: pytest.Item) -> float:
    marker = item.get_closest_marker("slow")
    if marker is None:
        return 0.0
    return float(marker.kwargs.get("expected_s", 1.0))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=_expected_seconds, reverse=True)  # stable: equal keys keep their order
