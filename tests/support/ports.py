"""Free ports on 127.0.0.1 for what a test starts.

A block of UDP ports and a TCP port are found the way the demo finds them (gcs/demo.py, one
definition for the product and its tests); a single UDP port is bound to port 0 here.
"""

from __future__ import annotations

import socket

from gcs.ports import free_tcp_port, free_udp_block, udp_ports_free

__all__ = ["free_tcp_port", "free_udp_block", "free_udp_port", "udp_ports_free"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
