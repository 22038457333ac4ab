"""Reads a run's recording back (``rerun.chunk.RrdReader``): each module's track, the world
events, the camera frames with their detection. For tests, benchmarks and summaries; a person
replays the file with ``modquad-gcs replay``."""

from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.view.live import RECORDING_NAME


@dataclass
class RunRecording:
    tracks: dict[int, list[tuple[float, float, float, float]]] = field(default_factory=dict)
    events: dict[str, list[str]] = field(default_factory=dict)  # kind -> texts, in order
    camera_frames: dict[int, int] = field(default_factory=dict)  # module -> frames
    camera_detections: dict[int, int] = field(default_factory=dict)  # module -> frames with a tag
    entities: set[str] = field(default_factory=set)


def recording_path(run: str | Path) -> Path:
    """The recording of ``run``: the file itself, or ``RECORDING_NAME`` in a run's log folder."""
    path = Path(run)
    if path.is_dir():
        candidate = path / RECORDING_NAME
        if candidate.is_file():
            return candidate
        found = sorted(path.glob("*.rrd"))
        if found:
            return found[-1]
        raise FileNotFoundError(f"{run}: no {RECORDING_NAME} (nor any .rrd) in this folder")
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no such recording")
    return path


def _seconds(value: Any) -> float:
    if value is None:
        return float("nan")
    total = getattr(value, "total_seconds", None)
    return float(total()) if total else float(value)


def read_recording(run: str | Path) -> RunRecording:
    from rerun.chunk import RrdReader

    out = RunRecording()
    tracks: dict[int, list[tuple[float, float, float, float]]] = defaultdict(list)
    events: dict[str, list[str]] = defaultdict(list)
    # Read eagerly: a run that was killed (or is still recording) leaves a file with no footer,
    # which store() refuses and the reader warns about; its chunks are all readable.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        chunks = list(RrdReader(recording_path(run)).stream().collect().stream())
    for chunk in chunks:
        entity = chunk.entity_path
        out.entities.add(entity)
        batch = chunk.to_record_batch()
        columns = batch.schema.names
        if entity == "/world/modules" and "Boxes3D:labels" in columns:
            times = batch.column("sim_time").to_pylist() if "sim_time" in columns else None
            labels = batch.column("Boxes3D:labels").to_pylist()
            centres = batch.column("Boxes3D:centers").to_pylist()
            for row, (names, points) in enumerate(zip(labels, centres, strict=True)):
                if names is None or points is None:
                    continue
                t = _seconds(times[row]) if times else float("nan")
                for name, (x, y, z) in zip(names, points, strict=False):
                    if name.isdigit():  # "7 (gps)" labels the estimate, not the truth
                        tracks[int(name)].append((t, x, y, z))
        elif entity.startswith("/events/") and "TextLog:text" in columns:
            kind = entity.removeprefix("/events/")
            for texts in batch.column("TextLog:text").to_pylist():
                events[kind].extend(texts or [])
        elif entity.startswith("/cameras/"):
            parts = entity.split("/")
            module = int(parts[2])
            if parts[-1] == "image" and "EncodedImage:blob" in columns:
                blobs = batch.column("EncodedImage:blob").to_pylist()
                count = sum(1 for b in blobs if b)
                out.camera_frames[module] = out.camera_frames.get(module, 0) + count
            elif parts[-1] == "tag" and "LineStrips2D:strips" in columns:
                strips = batch.column("LineStrips2D:strips").to_pylist()
                count = sum(1 for s in strips if s)
                out.camera_detections[module] = out.camera_detections.get(module, 0) + count
    out.tracks = {k: sorted(v) for k, v in tracks.items()}
    out.events = dict(events)
    return out
