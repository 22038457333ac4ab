"""A run's mission uploads: every assigned agent's mission with read-back, in parallel
(gcs/mission_upload.py `AgentLink.upload_verified`), each logged; and when each agent last
confirmed one (a heartbeat with no mission after that is a restarted agent).

Write-ahead: the `missions` record of what is uploaded is written first (gcs/run_log.py
`record_missions`) and every upload waits until it is on disk (`RunContext.make_durable`), so a
resume never finds an agent flying a mission its log does not have."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

from gcs.missions import AgentMission, MissionSet
from gcs.run_context import AssemblyFailed, RunContext

MAX_PARALLEL_UPLOADS = 16


class MissionUploader:
    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        self.uploaded_at: dict[int, float] = {}  # vehicle -> when its mission was confirmed

    def upload(self, missions: MissionSet, vehicles: list[int]) -> None:
        """Each vehicle's mission of `missions`; AssemblyFailed if any upload failed."""
        ctx = self.ctx
        ctx.make_durable()
        ctx.state.phase = "uploading missions"
        by_vehicle = missions.by_vehicle()

        def one(vid: int) -> tuple[int, Any]:
            return vid, ctx.agents.upload_verified(ctx.state.keys[vid], by_vehicle[vid].phases)

        with ThreadPoolExecutor(max_workers=min(MAX_PARALLEL_UPLOADS, len(vehicles))) as pool:
            results = list(pool.map(one, vehicles))
        bad = []
        for vid, result in results:
            self._log(vid, result, by_vehicle[vid])
            if not result.ok:
                bad.append(f"vehicle {vid}: {result.reason}")
            else:
                self.uploaded_at[vid] = ctx.session.clock()
        if bad:
            raise AssemblyFailed("mission upload failed: " + "; ".join(bad))

    def upload_rejoin(self, mission: AgentMission) -> Any:
        """A restarted agent's remaining phases; the upload result (logged)."""
        self.ctx.make_durable()
        result = self.ctx.agents.upload_verified(
            self.ctx.state.keys[mission.vehicle], mission.phases
        )
        self._log(mission.vehicle, result, mission, rejoin=True)
        if result.ok:
            self.uploaded_at[mission.vehicle] = self.ctx.session.clock()
        return result

    def confirmed_now(self, vehicle: int) -> None:
        """The agent's mission is as good as confirmed now (nothing left to give it)."""
        self.uploaded_at[vehicle] = self.ctx.session.clock()

    def _log(self, vid: int, result: Any, mission: AgentMission, **extra: Any) -> None:
        self.ctx.log(
            "upload",
            vehicle=vid,
            ok=result.ok,
            items=len(mission.phases),
            attempts=result.attempts,
            resends=result.resends,
            reason=result.reason,
            **extra,
        )
