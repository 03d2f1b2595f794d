"""Driving a session: step, run, pause, reset, take over, hand back, the person's input,
AdaRIP's update, a click in the scene, a replay's seek. Each route takes the session
through ``ControlledDep`` (refused while another connection holds the control lock)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from ...schemas import ControlAck, ControlInput, Picked, PickRequest, ResetRequest, RunRequest, SeekRequest, StepRequest
from ..deps import ControlledDep, TokenDep
from ..openapi import WRITE, errors
from .sessions import STATE, task_or_404

router = APIRouter(prefix="/api/sessions/{sid}", dependencies=[TokenDep], responses=errors(*WRITE, 404))


@router.post("/step", tags=["control"], **STATE)
def step(s: ControlledDep, body: StepRequest | None = None) -> dict:
    """Advance ``n`` decisions (default 1) and return the state."""
    for _ in range(body.n if body else 1):
        s.step_decision()
    return s.state(full=True)


@router.post("/run", tags=["control"], **STATE)
def run(s: ControlledDep, body: RunRequest | None = None) -> dict:
    s.run(body.rate_hz if body else None)
    return s.state()


@router.post("/pause", tags=["control"], **STATE)
def pause(s: ControlledDep) -> dict:
    s.pause()
    return s.state()


@router.post("/reset", tags=["control"], **STATE)
def reset(s: ControlledDep, body: ResetRequest | None = None) -> dict:
    if body and body.task is not None:
        task_or_404(body.task)
    s.reset(seed=body.seed if body else None, task=body.task if body else None)
    return s.state()


@router.post("/takeover", tags=["takeover"], **STATE)
def takeover(s: ControlledDep) -> dict:
    """A person takes the wheel (inputs: POST .../control or the session WebSocket)."""
    s.take_over()
    return s.state()


@router.post("/handback", tags=["takeover"], **STATE)
def handback(s: ControlledDep) -> dict:
    s.hand_back()
    return s.state()


@router.post("/control", tags=["takeover"], response_model=ControlAck)
def control(s: ControlledDep, body: ControlInput) -> dict:
    s.set_input(body.throttle, body.steer)
    return {"ok": True}


@router.post("/adapt", tags=["takeover"], **STATE)
def adapt(s: ControlledDep, wait: bool = False) -> dict:
    """"Adapt now": AdaRIP's update on the buffer; the model version increments when done
    (``wait=true`` returns after it)."""
    s.adapt(background=not wait)
    return s.state()


@router.post("/pick", tags=["scene"], response_model=Picked)
def pick(s: ControlledDep, body: PickRequest) -> dict:
    """The candidate nearest a world point (what a click in the scene does): its
    log-likelihood under each member, the aggregated score, its variance."""
    info = s.pick(body.x, body.y)
    if info is None:
        raise HTTPException(404, "no candidate within 3 m of that point")
    return info


@router.post("/seek", tags=["replay"], **STATE)
def seek(s: ControlledDep, body: SeekRequest) -> dict:
    s.seek(body.frame)
    return s.state()
