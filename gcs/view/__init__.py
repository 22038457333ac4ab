"""Live view of the fleet in the browser and the recording of a run (Rerun); see
``gcs/view/live.py`` for the entry points and docs/ARCHITECTURE.md "Live view and replay"."""

from gcs.view.live import RECORDING_NAME, LiveView, Recorder, start_live_view

__all__ = ["RECORDING_NAME", "LiveView", "Recorder", "start_live_view"]
