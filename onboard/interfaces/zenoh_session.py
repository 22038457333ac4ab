"""How every process of the stack opens its Zenoh session.

Multicast scouting is off: peers find each other only through explicit endpoints, so parallel
test runs and demos on one machine never cross-talk. The simulator (or a router) listens on an
endpoint such as tcp/127.0.0.1:7447; other processes connect to it.
"""

from __future__ import annotations

import json

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def open_session(
    listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer"
) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen or []))
    config.insert_json5("connect/endpoints", json.dumps(connect or []))
    return zenoh.open(config)


def error_reason(error: BaseException) -> str:
    """A Zenoh error as one line: its text without the Rust source location zenoh appends,
    whitespace (newlines from a bad endpoint included) collapsed."""
    return " ".join(str(error).split(" at /", 1)[0].split())
