"""The agents' periodic loops wake on a shared grid of the loop's clock.

A loop that sleeps `period` after its work drifts: the report loop and the failsafe tick of one
agent, and those of the agents hosted in one process, each woke the asyncio loop on its own
(8 agents: 64 wake-ups a second for two 4 Hz loops). Sleeping to the next multiple of `period`
instead keeps every loop at its rate and wakes the process once per grid point for all of them.
"""

from __future__ import annotations

import asyncio

EARLY_S = 1e-3  # asyncio may run a timer up to its clock resolution early: not a new tick


async def sleep_to_next_tick(period_s: float) -> None:
    """Sleep until the loop's clock reaches the next multiple of `period_s` (the one after,
    when that is less than EARLY_S away: we are waking just before it)."""
    remaining = period_s - asyncio.get_running_loop().time() % period_s
    await asyncio.sleep(remaining if remaining >= EARLY_S else remaining + period_s)
