"""`modquad-sitl`: N simulated PX4-like vehicles in one process, over real MAVLink/UDP.

Like PX4 multi-vehicle SITL, vehicle i (1-based) sends its offboard-API link to
127.0.0.1:(offboard-port-base + i), where its onboard agent or MAVSDK listens with udpin, and its
ground-station link to the GCS port, where one ground station hears the whole fleet. Each link
binds its own ephemeral local port and answers the address that last sent to it.

MAVLink system ids stop at 255, so the fleet is cut in blocks of SYSIDS_PER_GCS_PORT: vehicle i
has system id ((i - 1) mod 240) + 1 and sends its GCS link to gcs-port + (i - 1) // 240.

One thread: a selector over all sockets, physics at a fixed sim step, the autopilots' control
at CONTROL_HZ sim time, telemetry scheduled per message on wall time.

The clock is paced (sitl_mock/pacing.py): with --zenoh the world never runs more than one camera
period ahead of the slowest docking camera that reports to it, and `--speed` is a ceiling
(`--speed max`: none), so a flight is the same whatever the machine's load or the speed asked.

--key FILE (a fleet key, onboard/interfaces/signing.py): the ground-station links sign and accept only
signed frames, with link id = the ground-station link number + 1 (vehicle i: (i - 1) // 240 + 1,
the block its GCS port serves), so a frame is valid on its own link only. The offboard links stay unsigned: they stand for the vehicle's local link to its
companion computer, and MAVSDK does not sign (docs/SECURITY.md).
"""

from __future__ import annotations

import argparse
import heapq
import ipaddress
import math
import random
import resource
import selectors
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from types import FrameType
from typing import Any

from onboard.interfaces.faces import MODULE_WIDTH_M
from onboard.interfaces.signing import FleetKey, SigningClock, SigningCounts, load_key
from onboard.interfaces.zenoh_session import error_reason
from sitl_mock.autopilot import Autopilot
from sitl_mock.gps import DEFAULT_COMMON_FRACTION
from sitl_mock.links import UdpLink
from sitl_mock.pacing import DEFAULT_GRACE_S, Pacer
from sitl_mock.world import World

READY_PREFIX = "modquad-sitl: ready"
SYSIDS_PER_GCS_PORT = 240  # keeps clear of 245 (MAVSDK), 250-255 (QGC, MAVProxy, pymavlink)
PHYSICS_HZ = 100.0
LIGHT_PHYSICS_HZ = 50.0
CONTROL_HZ = 50.0
RTF_REPORT_S = 5.0  # a stderr line this often
RTF_WINDOW_S = 1.0  # the achieved real-time factor is measured over this much wall time
MAX_CATCH_UP_S = 1.0  # sim lagging further behind than this is given up (RTF drops below K)
MAX_STEP_BURST_S = 0.02  # wall time spent stepping physics before sockets are served again
HOLD_EPS_S = 1e-6  # world times this close count as equal (sums of float physics steps)
# Schedule a world standing for a camera keeps (sim s): released, it reaches the camera's next
# frame (one period on: 33 ms at 30 fps) at once. So at --speed 1 the cameras' work and the
# world's stepping to their next frame overlap instead of adding up (the hourglass at 1x ran at
# 0.3x real time, at `max` at 1x). Never ahead of the schedule: the ceiling holds. Below
# MAX_CATCH_UP_S, or the debt kept would be given up at once.
HELD_DEBT_S = 0.5 * MAX_CATCH_UP_S
MAX_SPEED = "max"  # --speed max: no ceiling while docking cameras pace the world
# ... and this one while none does: the agents' GPS staging loops look once per position, which
# the vehicles send at wall-clock rates, and the client protocols (MAVSDK, the ground station) run
# on wall time; much faster, a staging loop sees its vehicle move too far between its looks (t5
# at 13x flew 797 m instead of 14 m).
MAX_UNPACED_SPEED = 4.0


class CliError(Exception):
    """A bad command line: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one clear line instead of usage + error
        raise CliError(message)

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # `--opt=--`: argparse drops the "--" and hands the option an empty list instead
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def speed_argument(text: str) -> float:
    """--speed: a positive real-time factor, or `max` (infinite: as fast as pacing allows)."""
    if text.strip().lower() == MAX_SPEED:
        return math.inf
    try:
        speed = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number > 0 or 'max'") from None
    if not (speed > 0 and math.isfinite(speed)):
        raise argparse.ArgumentTypeError(f"{text!r}: a number > 0 or 'max'")
    return speed


def speed_text(speed: float) -> str:
    return MAX_SPEED if math.isinf(speed) else f"{speed:g}"


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulated world's options a demo passes on (`modquad-gcs demo` declares them with
    this too, so each is declared once): pace, seed, GPS error, wind."""
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--speed",
        type=speed_argument,
        default=1.0,
        help="the most sim time per wall second (a ceiling: docking cameras pace the clock); "
        "'max': as fast as they allow",
    )
    parser.add_argument(
        "--pace-grace",
        type=float,
        default=DEFAULT_GRACE_S,
        metavar="SECONDS",
        help="wall time a docking camera that stopped reporting still holds the clock",
    )
    parser.add_argument(
        "--no-pacing", action="store_true", help="run on wall time x --speed, whoever lags"
    )
    parser.add_argument("--gps-noise", type=float, default=1.0, metavar="SIGMA_M")
    parser.add_argument(
        "--gps-common",
        type=float,
        default=DEFAULT_COMMON_FRACTION,
        metavar="FRACTION",
        help="share of the GPS error variance all vehicles have in common (0: independent)",
    )
    parser.add_argument("--no-wind", action="store_true", help="simulate without wind")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="modquad-sitl", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, required=True, help="number of vehicles (ids 1..N)")
    p.add_argument("--layout", choices=("grid", "random"), default="grid")
    p.add_argument("--spacing", type=float, default=2.0, help="start spacing, m")
    add_world_arguments(p)
    p.add_argument(
        "--offboard-port-base",
        type=int,
        default=14540,
        help="vehicle i sends its offboard link to base+i; 0: no offboard links",
    )
    p.add_argument("--gcs-port", type=int, default=14550, help="0: no GCS links")
    p.add_argument(
        "--bind", default="127.0.0.1", help="local address of every link (loopback: 127.x.x.x)"
    )
    p.add_argument("--zenoh", metavar="ENDPOINT", help="publish world truth, listening here")
    p.add_argument(
        "--zenoh-connect",
        metavar="ENDPOINT",
        help="publish world truth through the Zenoh router (or peer) there (e.g. another host)",
    )
    p.add_argument("--light", action="store_true", help="cheap physics, lazy offboard links")
    p.add_argument("--key", metavar="FILE", help="fleet key: sign the GCS links, refuse unsigned")
    return p


@dataclass(frozen=True)
class Options:
    """The simulator's options, one field per command-line option (`argv` renders them)."""

    vehicles: int = 1
    layout: str = "grid"
    spacing: float = 2.0
    seed: int = 0
    speed: float = 1.0
    pace_grace: float = DEFAULT_GRACE_S
    no_pacing: bool = False
    gps_noise: float = 1.0
    gps_common: float = DEFAULT_COMMON_FRACTION
    no_wind: bool = False
    offboard_port_base: int = 14540
    gcs_port: int = 14550
    bind: str = "127.0.0.1"
    zenoh: str | None = None
    zenoh_connect: str | None = None
    light: bool = False
    key: str | None = None

    def argv(self) -> list[str]:
        """The command line that parses back into these options (a switch when true, nothing
        for an option not set)."""
        out: list[str] = []
        for f in fields(self):
            value = getattr(self, f.name)
            flag = "--" + f.name.replace("_", "-")
            if value is True:
                out.append(flag)
            elif f.name == "speed":
                out += [flag, speed_text(value)]
            elif value is not None and value is not False:
                out += [flag, str(value)]
        return out


def parse_options(argv: Sequence[str] | None) -> Options:
    ns = build_parser().parse_args(argv)
    options = Options(**vars(ns))
    validate(options)
    return options


def gcs_port_of(options: Options, index: int) -> int:
    return options.gcs_port + (index - 1) // SYSIDS_PER_GCS_PORT


def system_id_of(index: int) -> int:
    return (index - 1) % SYSIDS_PER_GCS_PORT + 1


def validate(o: Options) -> None:
    if not 1 <= o.vehicles <= 5000:
        raise CliError(f"--vehicles must be 1..5000, got {o.vehicles}")
    if not o.speed > 0:  # also false for NaN; infinite is --speed max
        raise CliError(f"--speed must be > 0 or max, got {o.speed}")
    if not (math.isfinite(o.pace_grace) and o.pace_grace > 0):
        raise CliError(f"--pace-grace must be a number of seconds > 0, got {o.pace_grace}")
    # NaN passes every comparison test for "too small": finiteness first.
    if not (math.isfinite(o.spacing) and o.spacing > MODULE_WIDTH_M):
        raise CliError(
            f"--spacing must exceed the module width {MODULE_WIDTH_M} m, got {o.spacing}"
        )
    if not (math.isfinite(o.gps_noise) and o.gps_noise >= 0):
        raise CliError(f"--gps-noise must be a finite number >= 0, got {o.gps_noise}")
    if not 0.0 <= o.gps_common <= 1.0:  # also false for NaN
        raise CliError(f"--gps-common must be a fraction in 0..1, got {o.gps_common}")
    if o.seed < 0:
        raise CliError(f"--seed must be >= 0, got {o.seed}")
    for flag, endpoint in (("--zenoh", o.zenoh), ("--zenoh-connect", o.zenoh_connect)):
        if endpoint is not None and not endpoint.strip():
            raise CliError(f"{flag}: empty endpoint (e.g. tcp/127.0.0.1:7447)")
    gcs_ports: set[int] = set()
    if o.gcs_port:
        last_gcs = gcs_port_of(o, o.vehicles)
        if not (o.gcs_port >= 1 and last_gcs <= 65535):
            raise CliError(f"GCS ports {o.gcs_port}..{last_gcs} out of range")
        gcs_ports = set(range(o.gcs_port, last_gcs + 1))
    if o.offboard_port_base:
        first, last = o.offboard_port_base + 1, o.offboard_port_base + o.vehicles
        if o.offboard_port_base < 0 or last > 65535:
            raise CliError(f"offboard ports {first}..{last} out of range")
        clash = sorted(p for p in gcs_ports if first <= p <= last)
        if clash:
            raise CliError(
                f"offboard ports {first}..{last} include the GCS port {clash[0]}: "
                "choose another --offboard-port-base or --gcs-port"
            )
    try:
        address = ipaddress.IPv4Address(o.bind)
    except ValueError:
        raise CliError(f"--bind {o.bind!r}: not an IPv4 address (e.g. 127.0.0.1)") from None
    if not address.is_loopback:
        # Its vehicles stand for ones on this machine: refused with --key too, never --insecure.
        raise CliError(
            f"--bind {o.bind}: refused, the simulator serves loopback addresses only "
            "(127.x.x.x), signed or not"
        )


# ---------------------------------------------------------------------------------------------


class Simulator:
    """The process: world, autopilots, sockets, and the single-threaded main loop."""

    def __init__(self, options: Options, world: World | None = None) -> None:
        """`world`: start from a prepared World (e.g. docked modules) instead of the CLI layout."""
        self.options = options
        self.world = world or World(
            options.vehicles,
            layout=options.layout,
            spacing=options.spacing,
            seed=options.seed,
            gps_noise_m=options.gps_noise,
            gps_common=options.gps_common,
            wind=not (options.no_wind or options.light),
        )
        if self.world.n != options.vehicles:
            raise CliError(f"the world has {self.world.n} modules, not {options.vehicles}")
        self.physics_dt = 1.0 / (LIGHT_PHYSICS_HZ if options.light else PHYSICS_HZ)
        self.control_every = max(1, round(1.0 / (CONTROL_HZ * self.physics_dt)))
        self.selector = selectors.DefaultSelector()
        self.autopilots: list[Autopilot] = []
        self.rtf = 0.0
        self._stop = False
        self._wall_start = time.monotonic()
        self._publisher: Any = None
        self.pacer: Pacer | None = None
        self._published_t = -math.inf  # the world time of the last snapshot sent
        self.key: FleetKey | None = load_key(options.key) if options.key else None
        # One signing time for every vehicle's link, stored beside the key file.
        self.signing_clock = SigningClock.for_key(self.key) if self.key is not None else None
        _raise_fd_limit(2 * options.vehicles + 64)
        now = time.monotonic()
        rng = random.Random(options.seed)
        for index in range(1, options.vehicles + 1):
            self._add_vehicle(index, now, rng)
        self.world.step(self.physics_dt)  # one step so every estimate exists before serving
        # Telemetry scheduling: a heap of (due wall time, autopilot index), lazily cleaned.
        self._due_heap: list[tuple[float, int]] = []
        self._scheduled = [math.inf] * len(self.autopilots)
        for index in range(len(self.autopilots)):
            self._schedule(index)

    def _add_vehicle(self, index: int, now: float, rng: random.Random) -> None:
        o = self.options
        sysid = system_id_of(index)
        offboard = gcs = None
        if o.offboard_port_base:
            offboard = UdpLink("offboard", sysid, ("127.0.0.1", o.offboard_port_base + index), o.bind)  # fmt: skip
        if o.gcs_port:
            gcs = UdpLink("gcs", sysid, ("127.0.0.1", gcs_port_of(o, index)), o.bind)
            if self.key is not None:  # link id: the ground-station link number + 1, as the GCS
                link_id = gcs_port_of(o, index) - o.gcs_port + 1
                name = f"vehicle {index} gcs link"
                gcs.enable_signing(self.key, link_id, name, self.signing_clock)
        autopilot = Autopilot(index, sysid, self.world, offboard, gcs, now=now, light=o.light, rng=rng)  # fmt: skip
        for state in autopilot.links:
            self.selector.register(state.link.sock, selectors.EVENT_READ, (autopilot, state))
        self.autopilots.append(autopilot)

    def request_stop(self, *_: object) -> None:
        self._stop = True

    def close(self) -> None:
        if self.pacer is not None:
            self.selector.unregister(self.pacer.wakeup)
            self.pacer.close()
        if self._publisher is not None:
            self._publisher.close()
        for autopilot in self.autopilots:
            autopilot.close()
        self.selector.close()
        if self.signing_clock is not None:
            self.signing_clock.close()  # the signing time is stored at exit

    # --- the loop ---------------------------------------------------------------------------

    def open_publisher(self) -> None:
        """Start publishing world truth on Zenoh (if asked for; never in light mode)."""
        o = self.options
        if (o.zenoh or o.zenoh_connect) and not o.light:
            self._publisher = _open_publisher(self.world, o.zenoh, o.zenoh_connect)
            if not o.no_pacing:
                self.pacer = Pacer(self._publisher.session, o.vehicles, o.pace_grace, log=_log_line)
                self.selector.register(self.pacer.wakeup, selectors.EVENT_READ, None)

    def run(self, ready: bool = True) -> None:
        if ready:
            print(self.ready_line(), flush=True)
        wall0 = self._wall_start = time.monotonic()
        sim0 = self.world.t
        window_wall, window_sim, last_report = wall0, sim0, wall0
        held_since: float | None = None  # wall time the world began standing at a camera's hold
        speed = self._speed_now()
        steps = 0
        while not self._stop:
            now = time.monotonic()
            hold = self._hold()
            stood = self.world.t >= hold - HOLD_EPS_S  # before this poll
            # whom we stand for: the report that ends the hold changes who limits
            stood_for = self.pacer.limiting() if stood and self.pacer is not None else None
            poll_started = now
            if stood:
                next_step_wall = math.inf  # held: a camera's report wakes the poll
            elif math.isinf(speed):
                next_step_wall = now
            else:
                next_step_wall = wall0 + (self.world.t + self.physics_dt - sim0) / speed
            due = min(next_step_wall, self._next_telemetry_due())
            self._poll_sockets(max(0.0, min(due - now, 0.05)))
            now = time.monotonic()
            hold = self._hold()
            if self._speed_now() != speed:  # --speed max: cameras began or ended pacing
                speed = self._speed_now()
                wall0, sim0 = now, self.world.t
            sim_target = math.inf if math.isinf(speed) else sim0 + (now - wall0) * speed
            wants_to_run = sim_target >= self.world.t + self.physics_dt
            # The wait counted: from the last poll that found us standing (or, the first
            # time, from this poll's start) to now, also when this poll's report released us.
            since = held_since if held_since is not None else poll_started if stood else None
            if since is not None and wants_to_run and self.pacer is not None:
                self.pacer.note_wait(now - since, stood_for)
            if self.world.t >= hold - HOLD_EPS_S and wants_to_run:
                # Standing for a camera: no more than HELD_DEBT_S of debt builds up meanwhile.
                held_since = now
                debt = min(sim_target - self.world.t, HELD_DEBT_S)
                wall0, sim0 = now, self.world.t + debt
                sim_target = sim0
            else:
                held_since = None
            if sim_target - self.world.t > MAX_CATCH_UP_S * max(1.0, speed):
                wall0, sim0 = now, self.world.t  # too far behind: give the debt up
                sim_target = sim0
            burst_end = now + MAX_STEP_BURST_S
            while (
                self.world.t + self.physics_dt <= sim_target + 1e-9
                and self.world.t < hold - HOLD_EPS_S
                and not self._stop
            ):
                self._step_physics()
                steps += 1
                if steps % self.control_every == 0:
                    self._control(time.monotonic())
                if time.monotonic() > burst_end:
                    break  # serve sockets and telemetry between bursts of catching up
            self._run_telemetry(time.monotonic())
            self._publish(hold)
            if now - window_wall >= RTF_WINDOW_S:
                self.rtf = (self.world.t - window_sim) / (now - window_wall)
                window_wall, window_sim = now, self.world.t
            if now - last_report >= RTF_REPORT_S:
                last_report = now
                self._report_rtf()

    def _speed_now(self) -> float:
        """The ceiling on the real-time factor now: --speed, or for `max` none while a docking
        camera paces the world and MAX_UNPACED_SPEED while none does."""
        speed = self.options.speed
        if math.isinf(speed) and (self.pacer is None or not self.pacer.holding):
            return MAX_UNPACED_SPEED
        return speed

    def _hold(self) -> float:
        """The world time the docking cameras let the world reach (infinite: no limit)."""
        return math.inf if self.pacer is None else self.pacer.hold(self.world.t)

    def _publish(self, hold: float) -> None:
        """The snapshot at the publisher's wall rate, and at once when the world reached a
        camera's next frame (that camera is waiting for it)."""
        publisher = self._publisher
        if publisher is None:
            return
        at_hold = self.world.t >= hold - HOLD_EPS_S and self.world.t > self._published_t
        if at_hold or publisher.due():
            publisher.publish(extra=self._snapshot_extra(), force=at_hold)
            self._published_t = self.world.t

    def ready_line(self) -> str:
        o = self.options
        parts = [f"{READY_PREFIX} {o.vehicles} vehicles"]
        if o.offboard_port_base:
            last = o.offboard_port_base + o.vehicles
            parts.append(f"offboard udp 127.0.0.1:{o.offboard_port_base + 1}..{last}")
        if o.gcs_port:
            parts.append(f"gcs udp 127.0.0.1:{o.gcs_port}")
        if self.key is not None:
            parts.append(f"gcs links signed (key {self.key.fingerprint})")
        return ", ".join(parts)

    def _report_rtf(self) -> None:
        _log_line(
            f"t={self.world.t:.2f} s wall={time.monotonic() - self._wall_start:.2f} s "
            f"{self._pace_report()} vehicles={self.options.vehicles}{self._signing_report()}"
        )

    def _pace_report(self) -> str:
        """`rtf=0.84 (target 4), waited 3.2 s for cameras (module 2 3.2 s)`."""
        text = f"rtf={self.rtf:.2f} (target {speed_text(self.options.speed)})"
        if self.pacer is not None:
            text += f", {self.pacer.summary()}"
        return text

    def summary_line(self) -> str:
        """What the run achieved, printed when it stops: simulated and wall time, the average
        real-time factor, and how long the world waited for cameras."""
        wall = time.monotonic() - self._wall_start
        rtf = self.world.t / wall if wall > 0 else 0.0
        text = (
            f"stopped: t={self.world.t:.2f} s in wall {wall:.2f} s, rtf {rtf:.2f} "
            f"(target {speed_text(self.options.speed)})"
        )
        if self.pacer is not None:
            text += f", {self.pacer.summary()}"
        return text

    def _signing_report(self) -> str:
        if self.key is None:
            return ""
        total = SigningCounts()
        for autopilot in self.autopilots:
            for state in autopilot.links:
                total.add(state.link.stats.signing)
        return (
            f" signing: rejected unsigned={total.unsigned} bad_signature={total.bad_signature} "
            f"replayed={total.replayed} wrong_link={total.wrong_link} "
            f"clock_behind={total.clock_behind} unsent={total.unsent}"
        )

    def _next_telemetry_due(self) -> float:
        return self._due_heap[0][0] if self._due_heap else math.inf

    def _schedule(self, index: int) -> None:
        """(Re)enter autopilot `index` in the telemetry heap if it became due earlier."""
        due = self.autopilots[index].next_due()
        if due < self._scheduled[index]:
            self._scheduled[index] = due
            heapq.heappush(self._due_heap, (due, index))

    def _run_telemetry(self, now: float) -> None:
        heap = self._due_heap
        while heap and heap[0][0] <= now:
            due, index = heapq.heappop(heap)
            if self._scheduled[index] != due:
                continue  # superseded by an earlier entry
            self._scheduled[index] = math.inf
            self.autopilots[index].tick_telemetry(now)
            self._schedule(index)

    def _poll_sockets(self, timeout: float) -> None:
        now = time.monotonic()
        for key, _ in self.selector.select(timeout):
            if key.data is None:  # the pacer's wake-up: a camera reported
                assert self.pacer is not None
                self.pacer.drain_wakeup()
                continue
            autopilot, state = key.data
            messages = state.link.receive()
            if messages:
                autopilot.handle(state, messages, now)
                self._schedule(autopilot.vid - 1)  # a reply may be pending, a rate changed

    def _step_physics(self) -> None:
        events = self.world.step(self.physics_dt)
        for event in events:
            self._announce(event)
        if events and self._publisher is not None:
            self._publisher.publish_events(events)

    def _snapshot_extra(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "rtf": round(self.rtf, 3),
            # a number, as before pacing; "max" for no ceiling (JSON has no infinity)
            "speed_target": MAX_SPEED if math.isinf(self.options.speed) else self.options.speed,
            "wall_s": round(time.monotonic() - self._wall_start, 3),
        }
        if self.pacer is not None:
            extra["pacing"] = self.pacer.stats()
        return extra

    def _control(self, now: float) -> None:
        dt = self.physics_dt * self.control_every
        for autopilot in self.autopilots:
            autopilot.update(now, dt)

    def _announce(self, event: dict[str, Any]) -> None:
        """World events become STATUSTEXT on the vehicles involved."""
        ids = [i for i in event.get("ids", []) if 1 <= i <= len(self.autopilots)]
        kind = event.get("type", "event")
        faces = event.get("faces", [])
        for k, vid in enumerate(ids):
            others = [str(i) for i in ids if i != vid]
            face = f" {faces[k]}" if k < len(faces) else ""
            text = f"{kind}{face} with {','.join(others)}" if others else kind
            self.autopilots[vid - 1].notify(text)
            self.autopilots[vid - 1].flush()


# --- Zenoh world publisher (sitl_mock/world_publisher.py) ---------------------------------------


def _open_publisher(world: World, listen: str | None, connect: str | None) -> Any:
    from sitl_mock.world_publisher import WorldPublisher  # zenoh only when asked for

    return WorldPublisher(
        world, listen=[listen] if listen else None, connect=[connect] if connect else None
    )


def _log_line(text: str) -> None:
    print(f"modquad-sitl: {text}", file=sys.stderr, flush=True)


def _raise_fd_limit(needed: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < needed:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(needed, soft)), hard))


def main(argv: Sequence[str] | None = None) -> int:
    try:
        options = parse_options(argv)
        simulator = Simulator(options)
    except (CliError, ValueError) as error:  # ValueError: the World refused the layout
        print(f"modquad-sitl: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"modquad-sitl: error: cannot open sockets: {error}", file=sys.stderr)
        return 2
    try:
        simulator.open_publisher()
    except Exception as error:  # zenoh raises its own types for bad or busy endpoints
        simulator.close()
        flag = f"--zenoh {options.zenoh}" if options.zenoh else f"--zenoh-connect {options.zenoh_connect}"  # fmt: skip
        message = " ".join(f"{flag}: {error_reason(error)}".split())  # one line, whatever the input
        print(f"modquad-sitl: error: {message}", file=sys.stderr)
        return 2

    def stop(signum: int, frame: FrameType | None) -> None:
        simulator.request_stop()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        simulator.run()
    finally:
        summary = simulator.summary_line()
        simulator.close()
    _log_line(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
