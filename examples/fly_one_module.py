"""Fly one module through TAKEOFF, STAGE and LAND with the onboard agent's own API.

Starts `modquad-sitl` with one vehicle and runs the module's agent (onboard/mission_agent.py) in
this process on the vehicle's offboard link, with a mission of three phases (onboard/phases.py).
The script plays the ground station's part of the phase protocol: TAKEOFF and STAGE are
barriers (the agent waits, hovering, until they are started); LAND follows STAGE by itself.
The simulator is stopped at the end, also on an error or Ctrl-C.

    python3 examples/fly_one_module.py [--speed 2]
"""

import argparse
import asyncio
import contextlib
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator

from onboard.agent import build_parser, hosted_args
from onboard.interfaces.phases import (
    AgentStatus,
    Land,
    Stage,
    Takeoff,
    global_to_offset,
    offset_to_global,
)
from onboard.mission_agent import Agent


@contextlib.contextmanager
def simulator(agent_port: int, speed: str) -> Iterator[None]:
    """`modquad-sitl --vehicles 1` sending its offboard link to our agent, from its ready line."""
    command = [sys.executable, "-m", "sitl_mock.sim", "--vehicles", "1", "--speed", speed]
    command += ["--offboard-port-base", str(agent_port - 1), "--gcs-port", "0"]
    with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as sim:
        try:
            if not any(line.startswith("modquad-sitl: ready") for line in sim.stdout or ()):
                raise RuntimeError(f"modquad-sitl exited with {sim.wait()} before it was ready")
            yield
        finally:
            sim.terminate()  # it closes its links and exits; leaving `with` waits for that


async def until(condition: Callable[[], bool], timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.1)


async def fly(agent: Agent) -> AgentStatus:
    stop = asyncio.Event()
    running = asyncio.create_task(agent.run(stop))  # its links, phase runner and reports
    t = agent.autopilot.telemetry
    try:
        await until(lambda: agent.vehicle_ready, 60)  # connected; position, home, armable
        home = (t.latitude_deg, t.longitude_deg)
        lat, lon = offset_to_global(*home, east_m=0.0, north_m=3.0)
        stage = Stage(latitude_deg=lat, longitude_deg=lon, altitude_m=2.0, heading_deg=0.0)
        mission = [Takeoff(altitude_m=2.0), stage, Land(barrier=False)]
        if (refused := agent.accept_mission(mission)) is not None:
            raise RuntimeError(f"mission refused: {refused}")
        for seq in (0, 1):  # the barriers, started as the ground station would
            if (refused := agent.start_phase(seq)[1]) is not None:
                raise RuntimeError(f"phase {seq} refused: {refused}")
            print(f"started phase {seq}: {mission[seq].kind.name}")
            await until(lambda: agent.status not in (AgentStatus.RUNNING, AgentStatus.LANDING), 120)
            _, north = global_to_offset(*home, t.latitude_deg, t.longitude_deg)
            where = f"{north:.1f} m north, {t.relative_altitude_m:.1f} m up"
            print(f"  {agent.status.name} at phase {agent.seq}, {where}")
            if agent.status is AgentStatus.FAILED:
                break  # it hovers; why is in its log (stderr)
        return agent.status
    finally:
        stop.set()
        await running


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_agent(autopilot_port: int) -> Agent:
    """Agent 1 from its command line, as `modquad-agent` builds it. This script is its ground
    station (it starts the phases itself), so the agent's ground-station link only listens."""
    argv = ["--id", "1", "--autopilot", f"udpin://127.0.0.1:{autopilot_port}"]
    argv += ["--gcs", f"udpin:127.0.0.1:{free_udp_port()}"]
    return Agent(hosted_args(build_parser().parse_args(argv))[0])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--speed", default="1", help="simulated time / wall time")
    args = parser.parse_args()
    port = free_udp_port()
    with simulator(port, args.speed):
        agent = open_agent(port)
        try:
            status = asyncio.run(fly(agent))
        finally:
            agent.close()
    print(f"module 1: {status.name}")
    return 0 if status is AgentStatus.DONE else 1


if __name__ == "__main__":
    raise SystemExit(main())
