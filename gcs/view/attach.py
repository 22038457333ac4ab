"""The view of a ground station that has no simulator beside it (`modquad-gcs assemble --view`,
`--record`): its own fleet state (GPS estimates, phases, link health) and events go out on a
private Zenoh endpoint of this process, which the live view or the recorder subscribes to like
any other Zenoh source (gcs/view/feed.py)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from gcs.fleet import FleetSession
from gcs.ports import free_tcp_port
from gcs.state_publisher import FleetStatePublisher
from gcs.view.live import LiveView, Recorder, start_live_view
from onboard.interfaces.zenoh_session import open_session


@contextlib.contextmanager
def fleet_view(
    session: FleetSession, *, live: bool, recording: str | Path | None
) -> Iterator[LiveView | Recorder]:
    """Publish `session`'s fleet on a private endpoint and view it: the live page when `live`
    (its URL is `.url`), else only the recording at `recording`."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    publisher = FleetStatePublisher(
        open_session(listen=[endpoint], mode="router"), owns_session=True
    )
    session.publisher = publisher
    view: LiveView | Recorder | None = None
    try:
        if live:
            view = start_live_view(endpoint, recording=recording)
        else:
            assert recording is not None, "a view that is neither live nor recorded"
            view = Recorder(recording, endpoint)
        yield view
    finally:
        if view is not None:
            view.close()
        session.publisher = None
        publisher.close()
