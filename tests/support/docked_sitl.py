"""`modquad-sitl` whose vehicles start as one docked structure on the ground (a test helper).

    python3 tests/support/docked_sitl.py STRUCTURE.json [modquad-sitl options]

STRUCTURE.json is a structure or plan file (planner/shapes.py load_structure; module ids must
be 1..N). Vehicle i starts at its module's cell x 0.5 m, yaw = its heading, so the magnets snap
on the first physics step; everything else is the real simulator (sitl_mock/sim.py), with the
same command line, ready line and signals. Reconfiguration flights start from here instead of
from a camera assembly.
"""

from __future__ import annotations

import math
import signal
import sys
from collections.abc import Sequence

from onboard.interfaces.faces import MODULE_WIDTH_M
from planner.shapes import load_structure
from sitl_mock.sim import Simulator, parse_options
from sitl_mock.world import World


def docked_layout(structure_path: str) -> list[tuple[float, float, float]]:
    modules = sorted(load_structure(structure_path).modules, key=lambda m: m.id)
    if [m.id for m in modules] != list(range(1, len(modules) + 1)):
        raise SystemExit("docked_sitl: module ids must be 1..N")
    return [
        (m.cell[0] * MODULE_WIDTH_M, m.cell[1] * MODULE_WIDTH_M, math.radians(m.heading.yaw_deg))
        for m in modules
    ]


def main(argv: Sequence[str]) -> int:
    layout = docked_layout(argv[0])
    options = parse_options(["--vehicles", str(len(layout)), *argv[1:]])
    world = World(
        len(layout),
        layout=layout,
        seed=options.seed,
        gps_noise_m=options.gps_noise,
        gps_common=options.gps_common,
        wind=not options.no_wind,
    )
    simulator = Simulator(options, world=world)
    simulator.open_publisher()
    signal.signal(signal.SIGINT, lambda *_: simulator.request_stop())
    signal.signal(signal.SIGTERM, lambda *_: simulator.request_stop())
    try:
        simulator.run()
    finally:
        simulator.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
