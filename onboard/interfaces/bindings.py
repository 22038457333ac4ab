"""Which link addresses need the fleet key: the one rule the ground station and the agent share.

A MAVLink link whose socket is reachable from beyond this machine (any address but loopback,
and 0.0.0.0 is every interface) takes commands from whoever can send it a datagram unless it is
signed. So such a link needs `--key FILE`, or an explicit `--insecure` from an operator who
accepts that (a bench network, a test); without either the program refuses with one line
saying so, exit 2. Loopback links need neither. The simulator serves loopback only
(sitl_mock/sim.py `validate`). docs/SECURITY.md, "Bound addresses".
"""

from __future__ import annotations

import ipaddress

from planner.errors import InputError

INSECURE_FLAG = "--insecure"
INSECURE_HELP = "allow an unsigned link on an address other machines can reach (no --key)"


class UnsignedExposureError(InputError):
    """A link other machines can reach, without a key and without --insecure."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8 (and ::1); False for every other address, 0.0.0.0 included."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_link_exposure(what: str, host: str, key: str | None, insecure: bool) -> None:
    """Refuse the link `what` (e.g. "--link udpin:0.0.0.0:14550") on `host` when other
    machines can reach it and it is neither signed (`key`) nor allowed unsigned (`insecure`)."""
    if key or insecure or is_loopback(host):
        return
    raise UnsignedExposureError(
        f"{what}: {host} is reachable from other machines and the link is unsigned: anyone "
        f"who can reach it could send it commands; give --key FILE (modquad-gcs keys new), "
        f"or {INSECURE_FLAG} to run unsigned anyway"
    )
