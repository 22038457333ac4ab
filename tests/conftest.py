"""Suite-wide collection order: the longest tests start first, each on its own worker.

pytest-xdist hands tests to its workers in collection order (with `--maxschedchunk 1`, two to
each worker to start with, then one at a time as they finish). A minutes-long test collected
late starts when the others are nearly done and runs on alone at the end. So tests marked
`slow(expected_s=...)` come first, longest first, each followed by one short test: the two
that a worker is handed at the start are then one long and one short, and the long ones spread
over the workers instead of queueing behind each other. The rest keep their order."""

from __future__ import annotations

import pytest


def _expected_seconds(item: pytest.Item) -> float:
    marker = item.get_closest_marker("slow")
    if marker is None:
        return 0.0
    return float(marker.kwargs.get("expected_s", 1.0))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    ranked = sorted(items, key=_expected_seconds, reverse=True)  # stable for equal keys
    long = [item for item in ranked if _expected_seconds(item) > 0]
    short = ranked[len(long) :]
    interleaved: list[pytest.Item] = []
    for k, item in enumerate(long):
        interleaved.append(item)
        if k < len(short):
            interleaved.append(short[k])
    items[:] = interleaved + short[len(long) :]
