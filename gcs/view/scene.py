"""What the view draws, as Rerun entities: one place that turns the stack's Zenoh payloads
(world truth, world events, fleet state and events, agents' state and camera frames) into logs on
a ``rerun.RecordingStream``. The live page and the recording use the same scene.

Entities (``docs/ARCHITECTURE.md`` "Live view and replay"):

- ``world/modules``: one box per module at its pose, one colour per structure;
  ``world/headings``: an arrow along each camera's axis; ``world/fov``: the camera's horizontal
  field of view as a wedge; ``world/target``: the plan's shape, ghosted (static);
  ``world/events``: a point where each dock (green) or collision (red) happened.
- ``fleet/status``: a markdown table per vehicle: phase, link health, position source.
- ``assembly/step``: the current step with done/total; ``assembly/docks``: docks done (scalar).
- ``events``: a text log of dock, collision and undock events and the fleet's events.
- ``cameras/<id>/image`` (JPEG), ``cameras/<id>/tag`` (detected corners),
  ``cameras/<id>/pose``: the estimated pose written over the frame.

Timelines: ``sim_time`` (the simulator's clock, for world data) and ``wall`` (unix time, for
everything).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

DEFAULT_HFOV_DEG = (
    90.0  # used until the simulator's calibration answers (sitl_mock/calibration.json)
)
FOV_RANGE_M = 1.5  # how far the drawn field-of-view wedge reaches
HEADING_LENGTH_M = 0.6
GHOST_RGBA = (160, 160, 255, 70)
DOCK_RGBA = (40, 200, 80, 255)
COLLISION_RGBA = (230, 40, 40, 255)
GPS_RGBA = (150, 150, 150, 255)
# A palette spread around the hue circle (golden angle): neighbouring structures differ.
_PALETTE_SIZE = 64


def _palette() -> np.ndarray:
    colours = []
    for k in range(_PALETTE_SIZE):
        h = (k * 0.618033988749895) % 1.0
        r, g, b = _hsv(h, 0.65, 0.95)
        colours.append((int(255 * r), int(255 * g), int(255 * b), 255))
    return np.array(colours, dtype=np.uint8)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


PALETTE = _palette()


def _metres_from(origin: tuple[float, float], lat: float, lon: float) -> tuple[float, float]:
    """East, north metres of (lat, lon) from origin (equirectangular: fine over a field)."""
    east = math.radians(lon - origin[1]) * 6378137.0 * math.cos(math.radians(origin[0]))
    north = math.radians(lat - origin[0]) * 6378137.0
    return round(east, 3), round(north, 3)


@dataclass
class VehicleStatus:
    """What the status table shows for one module (also the companion panel's JSON)."""

    id: int
    x: float | None = None
    y: float | None = None
    z: float | None = None
    yaw_deg: float | None = None
    source: str = "-"  # "truth" (simulator) or "gps" (the ground station's estimate)
    structure: int | None = None  # index of its structure in the last snapshot
    phase: str | None = None
    mode: str | None = None
    link: str = "-"  # "ok" / "lost" / heartbeat age and loss
    updated: float = 0.0  # unix time of the last update


@dataclass
class SceneState:
    vehicles: dict[int, VehicleStatus] = field(default_factory=dict)
    step: int | None = None
    step_done: int = 0
    step_total: int = 0
    docks: int = 0
    collisions: int = 0
    events: list[str] = field(default_factory=list)  # the last few, newest last
    sim_time: float | None = None
    frames: int = 0  # world frames logged
    camera_frames: int = 0


MAX_PANEL_EVENTS = 20


class FleetScene:
    """Logs the stack's data to one Rerun stream; thread-safe (Zenoh calls back on its threads).

    ``world_hz`` bounds how often world snapshots are drawn (the simulator sends up to 60 Hz);
    ``plan`` (a ``planner.plan.Plan``) is drawn ghosted once the fleet's centre is known.
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        *,
        plan: Any = None,
        world_hz: float = 10.0,
        hfov_deg: float = DEFAULT_HFOV_DEG,
        target_centre: tuple[float, float, float] | None = None,
    ) -> None:
        self.rec = stream
        self.plan = plan
        self.hfov = math.radians(hfov_deg)
        self.state = SceneState()
        self._lock = threading.Lock()
        self._world_period = 1.0 / world_hz if world_hz > 0 else 0.0
        self._next_world = 0.0
        self._target_centre = target_centre
        # Docks the plan makes (one per dock action): the page's progress when no assembly
        # runs in this process to give its step (``modquad-gcs view --plan``).
        self.docks_planned: int | None = None
        if plan is not None:
            self.set_plan(plan)
        self._target_z: float | None = None  # the height the ghost was last drawn at
        self._gps_origin: tuple[float, float] | None = None
        self._status_dirty = False
        self._last_status_log = 0.0

    def set_plan(self, plan: Any) -> None:
        """The plan whose shape is ghosted (an assembly in this process plans after the view
        starts)."""
        self.plan = plan
        self.docks_planned = sum(len(step.actions) for step in plan.steps if step.kind == "dock")

    # ------------------------------------------------------------------ world truth
    def world_due(self) -> bool:
        """Whether ``world`` would draw now (the feed skips decoding snapshots it would not)."""
        return time.monotonic() >= self._next_world

    def world(self, snap: Any) -> bool:
        """Draw a ``WorldSnapshot`` unless rate-limited; True if drawn."""
        now = time.monotonic()
        if now < self._next_world:
            return False
        self._next_world = now + self._world_period
        n = len(snap.modules)
        if n == 0:
            return False
        ids = np.fromiter((m.id for m in snap.modules), dtype=np.int64, count=n)
        pos = np.array([(m.x, m.y, m.z) for m in snap.modules], dtype=np.float32)
        yaw = np.fromiter((m.yaw for m in snap.modules), dtype=np.float32, count=n)
        structure_of = {}
        for k, members in enumerate(snap.structures):
            for vid in members:
                structure_of[vid] = k
        groups = np.array([structure_of.get(int(i), 0) for i in ids])
        colours = PALETTE[groups % _PALETTE_SIZE]
        w, h = snap.module_width_m, snap.module_height_m
        half = np.sin(yaw / 2), np.cos(yaw / 2)
        quats = np.stack([np.zeros(n), np.zeros(n), half[0], half[1]], axis=1)  # xyzw about z
        axis = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=1).astype(np.float32)
        front = pos + axis * (w / 2)
        left = self.hfov / 2
        ray_l = np.stack([np.cos(yaw + left), np.sin(yaw + left), np.zeros(n)], axis=1)
        ray_r = np.stack([np.cos(yaw - left), np.sin(yaw - left), np.zeros(n)], axis=1)
        wedges = np.stack(
            [front + ray_l * FOV_RANGE_M, front, front + ray_r * FOV_RANGE_M], axis=1
        ).astype(np.float32)
        rec = self.rec
        rec.set_time("sim_time", duration=float(snap.t))
        rec.set_time("wall", timestamp=time.time())
        rec.log(
            "world/modules",
            rr.Boxes3D(
                centers=pos,
                half_sizes=[w / 2, w / 2, h / 2],
                quaternions=quats,
                colors=colours,
                labels=[str(int(i)) for i in ids],
                show_labels=n <= 50,
                fill_mode="solid",
            ),
        )
        rec.log(
            "world/headings",
            rr.Arrows3D(origins=pos, vectors=axis * HEADING_LENGTH_M, colors=colours),
        )
        rec.log("world/fov", rr.LineStrips3D(wedges, colors=colours, radii=0.01))
        with self._lock:
            st = self.state
            st.sim_time = float(snap.t)
            st.frames += 1
            stamp = time.time()
            for row, vid in enumerate(ids.tolist()):
                v = st.vehicles.setdefault(vid, VehicleStatus(vid))
                v.x, v.y, v.z = (round(float(c), 3) for c in pos[row])
                v.yaw_deg = round(math.degrees(float(yaw[row])), 1)
                v.source = "truth"
                v.structure = int(groups[row])
                v.updated = stamp
            centre = pos.mean(axis=0)
        top = float(pos[:, 2].max())
        if self.plan is not None and (self._target_z is None or top > self._target_z + 0.5):
            # Centred where the fleet was first seen (the assembly centres its plan there), at
            # the height the fleet has climbed to (redrawn as it climbs).
            if self._target_centre is None:
                self._target_centre = (float(centre[0]), float(centre[1]), top)
            x, y, z = self._target_centre
            self._draw_target((x, y, max(top, z)))
        self._log_status_if_due()
        return True

    def _draw_target(self, centre: tuple[float, float, float]) -> None:
        """The plan's final shape, centred where the assembly centres it (the fleet's centre)."""
        plan = self.plan
        width = plan.module_width_m
        cells = np.array([m.cell for m in plan.modules], dtype=np.float32) * width
        cells -= cells.mean(axis=0)
        centres = np.column_stack([cells + np.array(centre[:2]), np.full(len(cells), centre[2])])
        self._target_z = centre[2]
        self.rec.log(
            "world/target",
            rr.Boxes3D(
                centers=centres,
                half_sizes=[width / 2, width / 2, 0.05],
                colors=[GHOST_RGBA],
                labels=[str(m.id) for m in plan.modules],
                show_labels=False,
                fill_mode="solid",
            ),
            static=True,
        )

    def world_event(self, event: dict[str, Any]) -> None:
        """A ``modquad/sim/events`` event (dock, collision, undock, release, take_command)."""
        kind = str(event.get("type", "?"))
        ids = event.get("ids") or [event.get("id")]
        text = f"{kind} {ids}"
        if kind == "dock":
            text += f" faces {event.get('faces')} lateral {event.get('lateral_mm', 0):.0f} mm"
        elif kind == "collision":
            text += f" {','.join(event.get('reasons') or [])}"
        rec = self.rec
        if "t" in event:
            rec.set_time("sim_time", duration=float(event["t"]))
        rec.set_time("wall", timestamp=time.time())
        level = rr.TextLogLevel.WARN if kind == "collision" else rr.TextLogLevel.INFO
        rec.log(f"events/{kind}", rr.TextLog(text, level=level))
        where = self._position_of(ids)
        with self._lock:
            if kind == "dock":
                self.state.docks += 1
            elif kind == "collision":
                self.state.collisions += 1
            self._remember(text)
            docks = self.state.docks
        if where is not None and kind in ("dock", "collision"):
            colour = DOCK_RGBA if kind == "dock" else COLLISION_RGBA
            rec.log(f"world/events/{kind}", rr.Points3D([where], colors=[colour], radii=0.12))
        if kind == "dock":
            rec.log("assembly/docks", rr.Scalars(docks))

    def _position_of(self, ids: list[Any]) -> tuple[float, float, float] | None:
        with self._lock:
            known = [self.state.vehicles.get(i) for i in ids if isinstance(i, int)]
        known = [v for v in known if v is not None and v.x is not None]
        if not known:
            return None
        return tuple(float(np.mean([getattr(v, a) for v in known])) for a in "xyz")

    # ------------------------------------------------------------------ ground station
    def fleet(self, body: dict[str, Any], *, truth: bool | None = None) -> None:
        """A ``modquad/gcs/fleet`` sample: phases and link health; positions from the GPS estimate
        (metres east/north of the first vehicle seen, drawn grey) for modules the simulator's truth
        has not shown; ``truth=True`` never draws the estimate."""
        stamp = time.time()
        gps: list[VehicleStatus] = []
        with self._lock:
            for entry in body.get("vehicles", []):
                vid = int(entry.get("sysid", 0)) + 240 * int(entry.get("link", 0) or 0)
                v = self.state.vehicles.setdefault(vid, VehicleStatus(vid))
                agent = entry.get("agent") or {}
                v.phase = agent.get("phase") or v.phase
                v.mode = entry.get("mode")
                age = entry.get("heartbeat_age_s")
                loss = entry.get("loss") or 0.0
                if entry.get("lost"):
                    v.link = "LOST"
                elif age is not None:
                    v.link = f"{age:.1f}s {100 * loss:.0f}%"
                lat, lon = entry.get("lat"), entry.get("lon")
                if v.source != "truth" and lat is not None and lon is not None:
                    if self._gps_origin is None:
                        self._gps_origin = (lat, lon)
                    v.x, v.y = _metres_from(self._gps_origin, lat, lon)
                    v.z = entry.get("relative_alt_m") or 0.0
                    v.source = "gps"
                    gps.append(v)
                v.updated = stamp
            self._status_dirty = True
            drawn = [(v.id, v.x, v.y, v.z) for v in gps]
        if drawn and truth is not True:
            # No simulator: the modules where the ground station estimates them (GPS), grey.
            self.rec.set_time("wall", timestamp=stamp)
            self.rec.log(
                "world/modules",
                rr.Boxes3D(
                    centers=[d[1:] for d in drawn],
                    half_sizes=[0.25, 0.25, 0.05],
                    colors=[GPS_RGBA],
                    labels=[f"{d[0]} (gps)" for d in drawn],
                ),
            )
        self._log_status_if_due()

    def fleet_event(self, event: dict[str, Any]) -> None:
        text = f"{event.get('kind')} vehicle {event.get('sysid')}: {event.get('detail') or ''}"
        self.rec.set_time("wall", timestamp=float(event.get("t") or time.time()))
        self.rec.log("events/fleet", rr.TextLog(text.strip(), level=rr.TextLogLevel.DEBUG))
        with self._lock:
            self._remember(text)

    def agent_state(self, body: dict[str, Any]) -> None:
        """A ``modquad/agent/<id>/state`` sample: the agent's own phase (newer than the fleet's)."""
        with self._lock:
            vid = int(body["id"])
            v = self.state.vehicles.setdefault(vid, VehicleStatus(vid))
            v.phase = body.get("phase") or v.phase
            self._status_dirty = True

    def assembly_step(self, step: int, done: int, total: int) -> None:
        """The ground station's current step (the live view's in-process hook, ``LiveView``)."""
        with self._lock:
            changed = (step, done, total) != (
                self.state.step,
                self.state.step_done,
                self.state.step_total,
            )
            self.state.step, self.state.step_done, self.state.step_total = step, done, total
        if not changed:
            return
        label = "staging" if step == 0 else f"step {step}"
        self.rec.set_time("wall", timestamp=time.time())
        self.rec.log("assembly/step", rr.TextDocument(f"**{label}**: {done}/{total} done"))
        self.rec.log("assembly/step_done", rr.Scalars(done))

    # ------------------------------------------------------------------ camera frames
    def camera_frame(self, module_id: int, jpeg: bytes, meta: dict[str, Any]) -> None:
        """A ``modquad/agent/<id>/camera`` frame with its detection (``onboard/camera_publisher``)."""
        rec = self.rec
        if "t" in meta:
            rec.set_time("sim_time", duration=float(meta["t"]))
        rec.set_time("wall", timestamp=time.time())
        base = f"cameras/{module_id}"
        rec.log(f"{base}/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        corners = meta.get("corners")
        if corners:
            strip = [*corners, corners[0]]
            label = f"tag {meta.get('tag_id')}"
            rec.log(f"{base}/tag", rr.LineStrips2D([strip], colors=[DOCK_RGBA], labels=[label]))
        else:
            rec.log(f"{base}/tag", rr.Clear(recursive=False))
        pose = meta.get("pose")
        if pose:
            text = ", ".join(f"{k} {v:.3f}" for k, v in pose.items() if isinstance(v, int | float))
            rec.log(f"{base}/pose", rr.TextDocument(text))
        with self._lock:
            self.state.camera_frames += 1

    # ------------------------------------------------------------------ status
    def _remember(self, text: str) -> None:
        self.state.events.append(text)
        del self.state.events[:-MAX_PANEL_EVENTS]

    def _log_status_if_due(self) -> None:
        now = time.monotonic()
        if now - self._last_status_log < 1.0:  # a table for 100 modules at most once a second
            return
        self._last_status_log = now
        lines = ["| id | phase | mode | link | position (source) |", "|---|---|---|---|---|"]
        with self._lock:
            vehicles = sorted(self.state.vehicles.values(), key=lambda v: v.id)
            for v in vehicles:
                where = "-" if v.x is None else f"{v.x:.2f}, {v.y:.2f}, {v.z or 0:.2f} ({v.source})"
                lines.append(
                    f"| {v.id} | {v.phase or '-'} | {v.mode or '-'} | {v.link} | {where} |"
                )
        self.rec.log("fleet/status", rr.TextDocument("\n".join(lines), media_type="text/markdown"))

    def snapshot(self) -> dict[str, Any]:
        """The companion panel's JSON: every module, the step, the last events."""
        with self._lock:
            st = self.state
            return {
                "t": time.time(),
                "sim_time": st.sim_time,
                "frames": st.frames,
                "camera_frames": st.camera_frames,
                "step": st.step,
                "step_done": st.step_done,
                "step_total": st.step_total,
                "docks": st.docks,
                "docks_planned": self.docks_planned,
                "collisions": st.collisions,
                "events": list(st.events),
                "modules": [
                    vars(v).copy() for v in sorted(st.vehicles.values(), key=lambda v: v.id)
                ],
            }
