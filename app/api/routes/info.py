"""``/api/info``: what a new session may be."""

from __future__ import annotations

from fastapi import APIRouter

from ...schemas import Info, SessionCreate
from ..deps import StateDep

router = APIRouter(prefix="/api", tags=["info"])


@router.get("/info", response_model=Info)
def info(state: StateDep) -> dict:
    """Tasks, agents, planners, query modes and the defaults of a new session."""
    from rip_core.names import AGENT_NAMES, PLANNER_NAMES, QUERY_MODES
    from rip_core.world.tasks import TASKS

    return {
        "tasks": [t.short_id for t in TASKS.values()],
        "agents": list(AGENT_NAMES),
        "planners": list(PLANNER_NAMES),
        "query_modes": list(QUERY_MODES),
        "defaults": SessionCreate().model_dump(),
        "token_required": bool(state.settings.token),
        "replay": [s.id for s in state.sessions.values() if s.kind == "replay"],
    }
