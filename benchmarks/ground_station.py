"""Ground-station intake and command round trip under a simulated fleet.

    python3 -m benchmarks.ground_station             # 10, 100, 500, 1000 vehicles, table + results
    python3 -m benchmarks.ground_station --sizes 1000 --duration 10 --tlog
    python3 -m benchmarks.ground_station generate --target 127.0.0.1:14550 --systems 10 \
        --duration 5

The load generator is a separate process (``generate``): N simulated systems per ground-station
port, 250 at most per port (system ids stop at 255), each sending pre-encoded MAVLink 2 frames
(sequence number and CRC patched per send) at 10 Hz telemetry (3 messages per tick) plus a 1 Hz
HEARTBEAT: 31 messages/s per vehicle, spread evenly in time, from several source ports per
target. It answers every COMMAND_LONG with COMMAND_ACK (ACCEPTED) from the commanded system.

The ground station side is the real gcs.fleet.FleetSession: one intake thread for every link.
Measured: messages offered (generator count) vs received (link count) -> loss; sequence-number
loss seen by the fleet model; CPU of the intake thread alone over the generator's active time;
COMMAND_LONG -> COMMAND_ACK round trip (first send to matched ACK) for 20 commands/s sent from
another thread while under load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import selectors
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import AGENT_COMPONENT, Px4MainMode, px4_custom_mode
from onboard.interfaces.phases import AgentStatus, DockState, ModeWord, PhaseKind

ROOT = Path(__file__).resolve().parents[1]

SYSTEMS_PER_LINK = 250
SO_TIMESTAMPNS = 35  # Linux; the socket module does not export it (SCM_TIMESTAMPNS is the same)
SOCKETS_PER_TARGET = 5
TICK_S = 0.1
SLOTS_PER_TICK = 10  # each tick is sent in 10 evenly spaced slots of 10 ms
HOME_LAT, HOME_LON = 39.9526, -75.1652
PX4_POSCTL = px4_custom_mode(Px4MainMode.POSCTL)
# The agent's HEARTBEAT custom_mode: phase 0, HOLD, WAITING.
AGENT_MODE_WORD = ModeWord(0, PhaseKind.HOLD, AgentStatus.WAITING, DockState.IDLE).encode()


# -------------------------------------------------------------------------- generator


@dataclass
class _SimSystem:
    sysid: int
    sock: socket.socket
    target: tuple[str, int]
    frames: dict[str, tuple[bytearray, int]]  # kind -> (template frame, crc_extra)
    seq: int = 0  # the autopilot's packet sequence
    agent_seq: int = 0  # the agent's (component 191), numbered separately


def _template(encoder: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> tuple[bytearray, int]:
    return bytearray(msg.pack(encoder)), msg.crc_extra


def _build_system(sysid: int, sock: socket.socket, target: tuple[str, int]) -> _SimSystem:
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    lat = int((HOME_LAT + sysid * 1e-5) * 1e7)
    lon = int(HOME_LON * 1e7)
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    messages = {
        "heartbeat": mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            armed,
            PX4_POSCTL,
            mavlink.MAV_STATE_ACTIVE,
            3,
        ),
        "global": mavlink.MAVLink_global_position_int_message(
            1000, lat, lon, 12_000, 2_000, 0, 0, 0, 9000
        ),
        "attitude": mavlink.MAVLink_attitude_message(1000, 0.01, -0.02, 1.57, 0.0, 0.0, 0.0),
        "local": mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -2.0, 0.0, 0.0, 0.0),
        "sys_status": mavlink.MAVLink_sys_status_message(
            0, 0, 0, 250, 15_800, 500, 87, 0, 0, 0, 0, 0, 0
        ),
        "gps": mavlink.MAVLink_gps_raw_int_message(0, 3, lat, lon, 12_000, 120, 150, 0, 0, 14),
    }
    frames = {kind: _template(enc, msg) for kind, msg in messages.items()}
    agent = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=AGENT_COMPONENT)
    frames["agent"] = _template(
        agent,
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            AGENT_MODE_WORD,
            mavlink.MAV_STATE_ACTIVE,
            3,
        ),
    )
    return _SimSystem(sysid, sock, target, frames)


def _frame(system: _SimSystem, kind: str) -> bytearray:
    """The template with this system's next sequence number and the CRC recomputed."""
    template, crc_extra = system.frames[kind]
    frame = bytearray(template)
    if kind == "agent":
        frame[4] = system.agent_seq
        system.agent_seq = (system.agent_seq + 1) & 0xFF
    else:
        frame[4] = system.seq
        system.seq = (system.seq + 1) & 0xFF
    crcbuf = frame[1:-2]
    crcbuf.append(crc_extra)
    crc = mavlink.x25crc(crcbuf).crc
    frame[-2] = crc & 0xFF
    frame[-1] = crc >> 8
    return frame


def _kernel_time_ns(ancillary: list[tuple[int, int, bytes]]) -> int | None:
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            seconds, nanoseconds = struct.unpack("qq", payload[:16])
            return seconds * 1_000_000_000 + nanoseconds
    return None


def _telemetry_kinds(tick: int) -> tuple[str, str, str]:
    # 3 messages per 10 Hz tick; once a second SYS_STATUS and GPS_RAW_INT replace ATTITUDE.
    phase = tick % 10
    if phase == 5:
        return ("global", "sys_status", "local")
    if phase == 7:
        return ("global", "gps", "local")
    return ("global", "attitude", "local")


class LoadGenerator:
    def __init__(
        self, targets: list[tuple[str, int]], systems_per_target: int, agents: bool = False
    ) -> None:
        self.agents = agents
        self.systems: list[_SimSystem] = []
        self.sockets: list[socket.socket] = []
        self.by_sock_sysid: dict[tuple[int, int], _SimSystem] = {}
        for target in targets:
            n_sockets = max(1, min(SOCKETS_PER_TARGET, systems_per_target))
            socks = []
            for _ in range(n_sockets):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.bind(("127.0.0.1", 0))
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                sock.setblocking(False)
                socks.append(sock)
            self.sockets.extend(socks)
            for i in range(systems_per_target):
                sock = socks[i % n_sockets]
                system = _build_system(i + 1, sock, target)
                self.systems.append(system)
                self.by_sock_sysid[(sock.fileno(), system.sysid)] = system
        self.sent = 0
        self.send_errors = 0
        self.commands = 0
        self._decoder = mavlink.MAVLink(None)
        self._ack_encoder = mavlink.MAVLink(None)
        self._selector = selectors.DefaultSelector()
        for sock in self.sockets:
            self._selector.register(sock, selectors.EVENT_READ)

    def _send(self, system: _SimSystem, frame: bytes | bytearray) -> None:
        try:
            system.sock.sendto(frame, system.target)
            self.sent += 1
        except OSError:  # full buffer or nobody listening: UDP, dropped
            self.send_errors += 1

    def _send_slot(self, tick: int, slot: int) -> None:
        kinds = _telemetry_kinds(tick)
        for index in range(slot, len(self.systems), SLOTS_PER_TICK):
            system = self.systems[index]
            # Heartbeats are spread over the second as well, one tick per system.
            if tick % 10 == (index // SLOTS_PER_TICK) % 10:
                self._send(system, _frame(system, "heartbeat"))
                if self.agents:
                    self._send(system, _frame(system, "agent"))
            for kind in kinds:
                self._send(system, _frame(system, kind))

    def answer_commands(self, timeout: float) -> None:
        for key, _ in self._selector.select(max(0.0, timeout)):
            sock: socket.socket = key.fileobj  # type: ignore[assignment]
            while True:
                try:
                    data, ancillary, _, peer = sock.recvmsg(65535, 64)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue
                self._answer(sock, data, peer, _kernel_time_ns(ancillary))

    def _answer(
        self, sock: socket.socket, data: bytes, peer: tuple[str, int], arrived_ns: int | None
    ) -> None:
        try:
            msg = self._decoder.decode(bytearray(data))
        except Exception:
            return
        if msg.get_msgId() != mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            return
        system = self.by_sock_sysid.get((sock.fileno(), msg.target_system))
        if system is None:
            return
        self.commands += 1
        # result_param2 carries how long the command sat in this process (µs, from the kernel's
        # arrival timestamp), so the benchmark can tell our share of the round trip from its own.
        held_us = 0 if arrived_ns is None else (time.time_ns() - arrived_ns) // 1000
        ack = mavlink.MAVLink_command_ack_message(
            msg.command,
            mavlink.MAV_RESULT_ACCEPTED,
            0,
            min(max(held_us, 0), 2**31 - 1),
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        enc = self._ack_encoder
        enc.srcSystem, enc.srcComponent, enc.seq = system.sysid, 1, system.seq
        system.seq = (system.seq + 1) & 0xFF
        with contextlib.suppress(OSError):
            sock.sendto(ack.pack(enc), peer)
            self.sent += 1

    def run(self, duration: float) -> None:
        start = time.monotonic()
        slots = round(duration / TICK_S) * SLOTS_PER_TICK
        slot_s = TICK_S / SLOTS_PER_TICK
        for n in range(slots):
            self.answer_commands(start + n * slot_s - time.monotonic())
            self._send_slot(n // SLOTS_PER_TICK, n % SLOTS_PER_TICK)

    def close(self) -> None:
        self._selector.close()
        for sock in self.sockets:
            sock.close()


def _parse_target(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if host != "127.0.0.1" or not port.isdigit():
        raise argparse.ArgumentTypeError(f"target must be 127.0.0.1:PORT, got {text!r}")
    return host, int(port)


def generate_main(args: argparse.Namespace) -> int:
    generator = LoadGenerator(args.target, args.systems, agents=args.agents)
    print(json.dumps({"ready": True, "vehicles": len(generator.systems)}), flush=True)
    t0 = time.monotonic()
    cpu0 = time.process_time()
    generator.run(args.duration)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    generator.answer_commands(0.3)  # acks for commands that arrived at the very end
    generator.close()
    print(
        json.dumps(
            {
                "sent": generator.sent,
                "send_errors": generator.send_errors,
                "commands": generator.commands,
                "wall_s": wall,
                "cpu_s": cpu,
            }
        ),
        flush=True,
    )
    return 0


# -------------------------------------------------------------------------- measurement


@dataclass
class Row:
    vehicles: int
    links: int
    tlog: bool
    offered_rate: float
    received_rate: float
    loss_pct: float
    seq_loss_pct: float
    intake_cpu_pct: float
    process_cpu_pct: float
    generator_cpu_pct: float
    rtt_p50_ms: float
    rtt_p99_ms: float
    rtt_max_ms: float
    held_p99_ms: float  # the generator's share: command arrival (kernel) to ACK sent
    ours_p99_ms: float  # RTT minus that share: ground station + loopback
    commands: int
    timeouts: int
    discovered: int
    load_average: float  # the machine's 1-minute load average at the end of the row


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


def measure(vehicles: int, duration: float, with_tlog: bool, tmpdir: Path) -> Row:
    from gcs.fleet import FleetSession
    from gcs.link import LinkHub
    from gcs.tlog import TlogWriter

    n_links = max(1, math.ceil(vehicles / SYSTEMS_PER_LINK))
    per_link = math.ceil(vehicles / n_links)
    hub = LinkHub.open(["udpin:127.0.0.1:0"] * n_links)
    tlog = TlogWriter(tmpdir / f"bench-{vehicles}.tlog") if with_tlog else None
    session = FleetSession(hub, tlog=tlog).start()
    targets = [f"127.0.0.1:{link.address[1]}" for link in hub.links]
    cmd = [sys.executable, "-m", "benchmarks.ground_station", "generate"]
    cmd += ["--systems", str(per_link)]
    cmd += ["--duration", str(duration)]
    for target in targets:
        cmd += ["--target", target]
    gen = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    rtts: list[float] = []
    held: list[float] = []
    timeouts = 0
    try:
        assert gen.stdout is not None
        json.loads(gen.stdout.readline())  # ready
        cpu0, wall0 = session.intake_cpu_time(), time.monotonic()
        proc0 = time.process_time()
        rtts, held, timeouts = _command_load(session, duration)
        stats = json.loads(gen.stdout.readline())
        cpu1, wall1 = session.intake_cpu_time(), time.monotonic()
        proc1 = time.process_time()
        gen.wait(timeout=10)
        time.sleep(0.3)  # drain what is still queued in the socket buffers
    finally:
        if gen.poll() is None:
            gen.kill()
            gen.wait()
        session.stop()
        hub.close()
        if tlog is not None:
            tlog.close()
    received = sum(link.stats.messages for link in hub.links)
    lost_seq = sum(v.autopilot_link.lost for v in session.fleet)
    seen_seq = sum(v.autopilot_link.received for v in session.fleet)
    wall = wall1 - wall0
    return Row(
        vehicles=per_link * n_links,
        links=n_links,
        tlog=with_tlog,
        offered_rate=stats["sent"] / stats["wall_s"],
        received_rate=received / stats["wall_s"],
        loss_pct=100.0 * max(0, stats["sent"] - received) / max(1, stats["sent"]),
        seq_loss_pct=100.0 * lost_seq / max(1, lost_seq + seen_seq),
        intake_cpu_pct=100.0 * (cpu1 - cpu0) / wall,
        process_cpu_pct=100.0 * (proc1 - proc0) / wall,
        generator_cpu_pct=100.0 * stats["cpu_s"] / stats["wall_s"],
        rtt_p50_ms=1e3 * _percentile(rtts, 0.50),
        rtt_p99_ms=1e3 * _percentile(rtts, 0.99),
        rtt_max_ms=1e3 * max(rtts, default=math.nan),
        held_p99_ms=1e3 * _percentile(held, 0.99),
        ours_p99_ms=1e3 * _percentile([r - h for r, h in zip(rtts, held, strict=True)], 0.99),
        commands=len(rtts) + timeouts,
        timeouts=timeouts,
        discovered=len(session.fleet),
        load_average=os.getloadavg()[0],
    )


def _command_load(
    session, duration: float, rate_hz: float = 20.0
) -> tuple[list[float], list[float], int]:
    """Send COMMAND_LONG to random discovered vehicles at ``rate_hz`` for ``duration`` seconds.

    Returns the round trips, the generator's share of each (its hold time, from the ACK's
    result_param2) and the number of timeouts.
    """
    rng = random.Random(6)
    results = []
    end = time.monotonic() + duration - 0.5  # leave the generator time to answer the last ones
    next_send = time.monotonic() + 0.5  # after discovery has started
    while time.monotonic() < end:
        time.sleep(max(0.0, next_send - time.monotonic()))
        next_send += 1.0 / rate_hz
        vehicles = [v for v in session.fleet]
        if not vehicles:
            continue
        v = rng.choice(vehicles)
        results.append(
            session.commands.send(
                v.link,
                v.system_id,
                1,
                mavlink.MAV_CMD_REQUEST_MESSAGE,
                (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,),
            )
        )
    rtts, held, timeouts = [], [], 0
    for future in results:
        try:
            outcome = future.result(timeout=5.0)
        except Exception:
            timeouts += 1
            continue
        if outcome.rtt_s is None:
            timeouts += 1
        else:
            rtts.append(outcome.rtt_s)
            held.append(outcome.result_param2 * 1e-6)
    return rtts, held, timeouts


def format_table(rows: list[Row], duration: float) -> str:
    lines = [
        "| vehicles | links | tlog | msg/s offered | msg/s received | loss % | seq loss % "
        "| intake CPU % | process CPU % | generator CPU % | RTT p50 ms | RTT p99 ms "
        "| RTT max ms | generator hold p99 ms | RTT - hold p99 ms | commands (timeouts) "
        "| load avg |",
        "|---:|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.vehicles} | {r.links} | {'yes' if r.tlog else 'no'} | {r.offered_rate:,.0f} "
            f"| {r.received_rate:,.0f} | {r.loss_pct:.3f} | {r.seq_loss_pct:.3f} "
            f"| {r.intake_cpu_pct:.1f} | {r.process_cpu_pct:.1f} | {r.generator_cpu_pct:.1f} "
            f"| {r.rtt_p50_ms:.2f} | {r.rtt_p99_ms:.2f} | {r.rtt_max_ms:.2f} "
            f"| {r.held_p99_ms:.2f} | {r.ours_p99_ms:.2f} "
            f"| {r.commands} ({r.timeouts}) | {r.load_average:.1f} |"
        )
    return "\n".join(lines)


def bench_main(args: argparse.Namespace) -> int:
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            for _ in range(args.repeat):
                rows.append(measure(size, args.duration, False, Path(tmp)))
                print(format_table(rows[-1:], args.duration).splitlines()[-1], flush=True)
        if args.tlog:
            for _ in range(args.repeat):
                rows.append(measure(max(args.sizes), args.duration, True, Path(tmp)))
                print(format_table(rows[-1:], args.duration).splitlines()[-1], flush=True)
    table = format_table(rows, args.duration)
    header = (
        "# Ground-station intake and command round trip\n\n"
        "`python3 -m benchmarks.ground_station` runs the real `gcs.fleet.FleetSession`: one intake thread "
        "for all links, plain UDP sockets (`recvfrom`, 8 MB `SO_RCVBUF`), frames CRC-checked "
        "and decoded with pymavlink; GLOBAL_POSITION_INT, ATTITUDE and LOCAL_POSITION_NED take "
        "the fast path (payload tuples, no message objects), everything else "
        "`MAVLink.decode`; 1 Hz GCS heartbeats go out to every vehicle address.\n\n"
        "Load: a separate generator process, 31 msg/s per vehicle (3 telemetry messages at "
        f"10 Hz + 1 Hz HEARTBEAT), at most {SYSTEMS_PER_LINK} systems per link (port), "
        f"{SOCKETS_PER_TARGET} source ports per link, sends spread evenly over each 100 ms; "
        f"{args.duration:g} s per row; 20 COMMAND_LONG/s to random vehicles from another "
        "thread, each ACKed by the generator.\n\n"
        "Columns: loss = 1 - received/sent; seq loss from MAVLink sequence numbers as the "
        "fleet model sees them; intake CPU = CPU time of the intake thread / wall time "
        "(`pthread_getcpuclockid`); process CPU = the whole ground-station process; "
        "RTT = first send to matched COMMAND_ACK, measured in the intake thread; generator "
        "hold = how long each command sat in the generator process (kernel arrival timestamp, "
        "`SO_TIMESTAMPNS`, to its ACK send; reported back in the ACK's result_param2); "
        "RTT - hold = the rest: ground station (send, wake-up, queue, match) and loopback; "
        "tlog = every received and sent packet also written to a .tlog.\n\n"
        f"Machine: {_cpu_count()} cores shared with other engineers' work, Python "
        f"{sys.version.split()[0]}. The load average column is the machine's 1-minute load at "
        "the end of each row: above ~2 (the core count) the ground station, the generator and "
        "everyone else queue for the CPUs, and the RTT tail measures that queue more than "
        "this code (loss stays 0 while the socket buffers absorb the stalls).\n\n"
    )
    print(table)
    out = ROOT / "benchmarks" / "results" / "ground_station.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + table + "\n")
    print(f"written to {out.relative_to(ROOT)}")
    return 0


def _cpu_count() -> int:
    return os.cpu_count() or 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode")
    gen = sub.add_parser("generate", help="run only the load generator")
    gen.add_argument("--target", type=_parse_target, action="append", required=True)
    gen.add_argument("--systems", type=int, default=10, help="systems per target (<= 250)")
    gen.add_argument("--duration", type=float, default=5.0)
    gen.add_argument("--agents", action="store_true", help="also a 1 Hz agent heartbeat (191)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 500, 1000])
    parser.add_argument("--duration", type=float, default=6.0)
    parser.add_argument("--repeat", type=int, default=1, help="rows per size")
    parser.add_argument("--tlog", action="store_true", help="also run the largest size with a tlog")
    args = parser.parse_args(argv)
    if args.mode == "generate":
        if not 1 <= args.systems <= SYSTEMS_PER_LINK:
            parser.error(f"--systems must be 1..{SYSTEMS_PER_LINK}")
        return generate_main(args)
    return bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
