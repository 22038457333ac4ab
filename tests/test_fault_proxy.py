"""The UDP fault proxy (tests/support/fault_proxy.py) does what it is told, reproducibly, and cleans up."""

from __future__ import annotations

import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from tests.support.fault_proxy import FaultProxy, FaultSpec, main

HOST = "127.0.0.1"
PACKET = struct.Struct("<Id")  # index, send time
TAIL_S = 0.2  # after the expected datagrams, how long extra ones (which would fail) may come


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.bind((HOST, 0))
    return s


@pytest.fixture
def gcs() -> Iterator[socket.socket]:
    s = _socket()
    yield s
    s.close()


@pytest.fixture
def vehicle() -> Iterator[socket.socket]:
    s = _socket()
    yield s
    s.close()


def _receive(
    sock: socket.socket, count: int | Callable[[], int | None] = 1, limit_s: float = 10.0
) -> list[tuple]:
    """(data, sender, arrival time) until `count` datagrams came (a callable gives the count
    once it is known, None before), then whatever else comes within TAIL_S: waiting on the
    count, not on a quiet spell, keeps a busy machine's stalls from cutting a burst short."""
    expected = count if callable(count) else lambda: count
    out: list[tuple] = []
    deadline = time.monotonic() + limit_s
    tail_end = math.inf
    while (now := time.monotonic()) < min(deadline, tail_end):
        if select.select([sock], [], [], min(0.05, deadline - now))[0]:
            data, sender = sock.recvfrom(65535)
            out.append((data, sender, time.monotonic()))
        want = expected()
        if want is not None and len(out) >= want and tail_end == math.inf:
            tail_end = time.monotonic() + TAIL_S
    return out


def _send(sock: socket.socket, to: tuple[str, int], n: int, gap_s: float = 0.0) -> None:
    for i in range(n):
        sock.sendto(PACKET.pack(i, time.monotonic()), to)
        if gap_s:
            time.sleep(gap_s)
        elif i % 100 == 99:
            time.sleep(0.002)  # let the proxy drain its socket; we test its faults, not ours


def _indices(received: list[tuple]) -> list[int]:
    return [PACKET.unpack(data)[0] for data, _, _ in received]


def _through(spec: FaultSpec, n: int, seed: int = 1, gap_s: float = 0.0) -> tuple[list, FaultProxy]:
    gcs, vehicle = _socket(), _socket()
    try:
        with FaultProxy(gcs.getsockname(), up=spec, seed=seed) as proxy:
            # Send from a thread: arrival times are taken as the datagrams come in.
            sender = threading.Thread(target=_send, args=(vehicle, proxy.address, n, gap_s))
            sender.start()

            def delivered() -> int | None:  # known once everything sent has gone through
                done = not sender.is_alive() and proxy.stats["up"].received == n and proxy.idle
                return proxy.stats["up"].sent if done else None

            received = _receive(gcs, delivered)
            sender.join()
        return received, proxy
    finally:
        gcs.close()
        vehicle.close()


def test_a_clean_proxy_delivers_everything_in_order() -> None:
    received, proxy = _through(FaultSpec(), 500)
    assert _indices(received) == list(range(500))
    assert proxy.stats["up"].received == proxy.stats["up"].sent == 500


def test_loss_rate_matches_the_setting_and_the_counters() -> None:
    n = 2000
    received, proxy = _through(FaultSpec(loss=0.3), n)
    lost = n - len(received)
    assert abs(lost / n - 0.3) < 0.04  # 4 standard deviations of a binomial at n = 2000
    assert proxy.stats["up"].dropped == lost
    assert len(set(_indices(received))) == len(received)


def test_delay_and_jitter_stay_within_their_bounds_and_spread() -> None:
    received, _ = _through(FaultSpec(delay_s=0.1, jitter_s=0.05), 200, gap_s=0.002)
    latencies = [t - PACKET.unpack(data)[1] for data, _, t in received]
    assert len(latencies) == 200
    assert min(latencies) >= 0.05  # never sooner than delay - jitter
    # A busy machine only ever adds latency, to some datagrams: the bulk shows the bounds.
    ranked = sorted(latencies)
    assert ranked[180] < 0.15 + 0.02  # 90 % within delay + jitter (and scheduling slack)
    assert ranked[20] < 0.07 and ranked[180] > 0.13  # spread over the whole range


def test_duplication_sends_a_second_copy() -> None:
    received, proxy = _through(FaultSpec(duplicate=1.0), 100)
    assert sorted(_indices(received)) == sorted(list(range(100)) * 2)
    assert proxy.stats["up"].duplicated == 100 and proxy.stats["up"].sent == 200


def test_corruption_flips_a_few_bits_and_keeps_the_length() -> None:
    gcs, vehicle = _socket(), _socket()
    payload = bytes(range(64))
    try:
        with FaultProxy(gcs.getsockname(), up=FaultSpec(corrupt=1.0), seed=3) as proxy:
            for _ in range(50):
                vehicle.sendto(payload, proxy.address)
            received = _receive(gcs, 50)
    finally:
        gcs.close()
        vehicle.close()
    assert len(received) == 50
    for data, _, _ in received:
        assert len(data) == len(payload) and data != payload
        flipped = sum(bin(a ^ b).count("1") for a, b in zip(data, payload, strict=True))
        assert 1 <= flipped <= 3
    assert proxy.stats["up"].corrupted == 50


def test_reordering_lets_later_packets_overtake_and_loses_none() -> None:
    received, proxy = _through(FaultSpec(reorder=0.3, reorder_s=0.05), 100, gap_s=0.005)
    order = _indices(received)
    assert sorted(order) == list(range(100))
    assert order != sorted(order)
    assert proxy.stats["up"].reordered > 10


def test_the_same_seed_gives_the_same_fates_and_another_seed_does_not() -> None:
    spec = FaultSpec(loss=0.5, duplicate=0.2)
    first = sorted(_indices(_through(spec, 300, seed=7)[0]))
    again = sorted(_indices(_through(spec, 300, seed=7)[0]))
    other = sorted(_indices(_through(spec, 300, seed=8)[0]))
    assert first == again
    assert first != other


def test_replies_go_back_to_the_peer_that_sent_and_peers_stay_distinct(
    gcs: socket.socket, vehicle: socket.socket
) -> None:
    agent = _socket()
    try:
        with FaultProxy(gcs.getsockname(), down=FaultSpec(delay_s=0.01)) as proxy:
            vehicle.sendto(b"vehicle", proxy.address)
            agent.sendto(b"agent", proxy.address)
            heard = {data: sender for data, sender, _ in _receive(gcs, 2)}
            assert set(heard) == {b"vehicle", b"agent"}
            assert heard[b"vehicle"] != heard[b"agent"]  # the ground station sees two peers
            assert proxy.peers == 2
            gcs.sendto(b"to vehicle", heard[b"vehicle"])
            gcs.sendto(b"to agent", heard[b"agent"])
            assert [d for d, _, _ in _receive(vehicle)] == [b"to vehicle"]
            assert [(d, s) for d, s, _ in _receive(agent)] == [(b"to agent", proxy.address)]
            assert proxy.stats["down"].sent == 2
    finally:
        agent.close()


def test_retarget_sends_the_same_peers_to_another_ground_station(
    gcs: socket.socket, vehicle: socket.socket
) -> None:
    other = _socket()
    try:
        with FaultProxy(gcs.getsockname()) as proxy:
            vehicle.sendto(b"one", proxy.address)
            (_, first_peer, _), *_ = _receive(gcs)
            proxy.retarget(other.getsockname())
            vehicle.sendto(b"two", proxy.address)
            assert [(d, s) for d, s, _ in _receive(other)] == [(b"two", first_peer)]
    finally:
        other.close()


def test_stop_frees_the_listening_and_upstream_ports(
    gcs: socket.socket, vehicle: socket.socket
) -> None:
    proxy = FaultProxy(gcs.getsockname()).start()
    vehicle.sendto(b"hello", proxy.address)
    (_, upstream, _), *_ = _receive(gcs)
    proxy.stop()
    proxy.stop()  # idempotent
    for port in (proxy.port, upstream[1]):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, port))  # would raise EADDRINUSE if the proxy still held it
        s.close()


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="loss"):
        FaultSpec(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        FaultSpec(delay_s=-0.1)
    assert main(["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--loss", "2"]) == 2
