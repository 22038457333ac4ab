"""Suite-wide collection order: the longest work starts first, each long unit on its own worker.

pytest-xdist (`--dist loadgroup`, pyproject) hands out units of work in collection order: a
test, or every test of one `xdist_group` (the camera flights share one, so that they run one
after another instead of starving each other's cameras). Each worker gets one unit, then a
second, then one more whenever it has two tests or fewer left. A minutes-long test collected
late starts when the others are nearly done and runs on alone at the end; a long test handed
to a worker second waits behind its first. So the units are ranked by their tests'
`slow(expected_s=...)`: the longest ones first, one per worker but the last, then as many
short ones as there are workers (each worker's second, and the last worker's first), then the
other long units, each followed by a short one. The rest keep their order."""

from __future__ import annotations

import pytest


def _expected_seconds(item: pytest.Item) -> float:
    marker = item.get_closest_marker("slow")
    if marker is None:
        return 0.0
    return float(marker.kwargs.get("expected_s", 1.0))


def _unit(item: pytest.Item) -> str:
    group = item.get_closest_marker("xdist_group")
    if group is None:
        return item.nodeid
    return "group " + str(group.args[0] if group.args else group.kwargs.get("name"))


def _workers(config: pytest.Config) -> int:
    workers = getattr(config.option, "numprocesses", None)
    return workers if isinstance(workers, int) and workers > 1 else 2


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    units: dict[str, list[pytest.Item]] = {}
    for item in items:
        units.setdefault(_unit(item), []).append(item)
    seconds = {unit: sum(map(_expected_seconds, tests)) for unit, tests in units.items()}
    ranked = sorted(units, key=lambda unit: seconds[unit], reverse=True)  # stable for ties
    long = [unit for unit in ranked if seconds[unit] > 0]
    short = ranked[len(long) :]
    workers = _workers(config)
    # The longest units, one per worker but the last; then short ones: the second unit each
    # worker is handed waits behind its first, and the last worker starts on short tests.
    order = long[: workers - 1] + short[:workers]
    rest_long, rest_short = long[workers - 1 :], short[workers:]
    while rest_long or rest_short:
        if rest_long:
            order.append(rest_long.pop(0))
        if rest_short:
            order.append(rest_short.pop(0))
    items[:] = [item for unit in order for item in units[unit]]
