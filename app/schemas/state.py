"""A session's state, as ``GET /api/sessions/{sid}`` returns it and the WebSocket streams
it (``{"type": "state", ...}``): ``LiveState`` for a live session or the Demo's tour,
``ReplayState`` for a recording, told apart by ``kind``. Built by the sessions'
``state()`` from the step-table rows the scene draws (``app.session.rows``)."""

from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

Mode = Literal["paused", "running", "waiting", "done"]


class _Out(BaseModel):
    model_config = ConfigDict(extra="ignore")


class PilotInfo(_Out):
    """The WebSocket connection holding the session's control lock: who, since when. Its
    key is not here: only the holder's own ``hello`` says it (``WsHello.you.id``)."""

    name: str
    since: float = Field(description="unix time it took the lock")


class Event(_Out):
    """One entry of the event log."""

    kind: str = Field(description="query | takeover | intervention | hand_back | infraction | episode_end | crash_labels (a person's decisions before a crash, left out of AdaRIP's buffer)")
    step: int = Field(description="control step within the episode")
    t: float = Field(description="simulated time [s]")
    driver: str = Field(description="who drove that step")
    what: Optional[str] = Field(None, description="an infraction's kind, an episode end's reason")


class TimelineMark(_Out):
    kind: str = Field(description="query | takeover | intervention | hand_back | infraction | episode_end")
    t: float
    step: int
    driver: str
    frame: Optional[int] = Field(None, description="replay: the recorded row (a click seeks there)")
    what: Optional[str] = Field(None, description="infraction kinds (comma-separated), an episode end's reason")


class Timeline(_Out):
    """The whole episode's history: one point per decision (t, u, tau, step, and in a
    replay frame, the same length each), one mark per event."""

    episode: int
    t: list[float]
    u: list[float]
    tau: list[Optional[float]]
    step: list[int]
    frame: Optional[list[int]] = None
    marks: list[TimelineMark]


class EpisodeEnd(_Out):
    why: str = Field(description="success | collision | offroad | timeout | demo_time | reset | closed")
    driver: str = Field(description="who drove the last step")
    episode_index: int
    t: float
    task: str


class Picked(_Out):
    """The candidate nearest a clicked point."""

    index: int
    distance_m: float
    loglik: list[float] = Field(description="[K] log q_k(y|x) under each member")
    score: Optional[float] = Field(description="the aggregated objective")
    variance: float = Field(description="Var_k log q_k(y|x)")
    chosen: bool


class PlanArrays(_Out):
    """The shown decision's ``PlanResult`` at full precision."""

    model_config = ConfigDict(extra="allow")
    candidates: list[list[list[float]]] = Field(description="[N, T, 2] ego frame")
    loglik: list[list[float]] = Field(description="[K, N] log q_k(y_n|x)")
    score: list[Optional[float]] = Field(description="[N] aggregated objective")
    chosen: int
    plan: list[list[float]] = Field(description="[T, 2] y*, ego frame")
    u: Optional[float] = Field(description="Var_k log q_k(y*|x), Eq. (var); null without an ensemble")
    loglik_chosen: list[Optional[float]] = Field(description="[K]")


class TourStage(_Out):
    stage: str
    task: str
    seed: int
    what: str


class TourStageResult(_Out):
    model_config = ConfigDict(extra="allow")
    stage: str
    task: str
    seed: int
    end: str
    driver: str
    t: float
    decisions: int
    u_median: Optional[float]
    u_p90: Optional[float]
    queries: int
    expert_steps: int
    steps: Optional[int] = Field(None, description="control steps of the stage")
    rip_steps: Optional[int] = Field(None, description="of those, the ones RIP drove")
    autopilot_crashes: int
    model_version: int
    tau: Optional[float]
    note: Optional[str] = None


class SceneMeasure(_Out):
    model_version: int
    u_median: float = Field(description="median u(y*) over the episode's (or stage's) decisions planned by this version")
    decisions: int
    steps: int
    rip_steps: int = Field(description="of those steps, the ones RIP drove")


class AdaptationEffect(_Out):
    """u on the current scene (task, seed) before and after the last update."""

    task: str
    seed: int
    model_version: int = Field(description="the model version now")
    before: Optional[SceneMeasure] = Field(description="the latest drive of this scene with an earlier version (null: none)")
    after: Optional[SceneMeasure] = Field(description="this version's drive of the scene: the running episode, else the latest ended one (null: none yet)")
    ratio: Optional[float] = Field(description="after / before of the median u")
    line: str = Field(description="one line: whether the update lowered u here and changed who drove")


class TourState(_Out):
    stage: int = Field(description="the stage now (= len(stages) once the tour is over)")
    stages: list[TourStage]
    log: list[TourStageResult]
    summary: Optional[str]
    adapting: bool


class AdaptRun(_Out):
    """What "Adapt now" (or the Demo's update) is fine-tuning."""

    since: float = Field(description="unix time it started")
    seconds: float = Field(description="how long it has run")
    demonstrations: int = Field(description="the buffer it learns from")
    members: int = Field(description="ensemble members fine-tuned (all at once)")
    steps: int = Field(description="optimiser steps")
    replay: bool = Field(description="Town demonstrations mixed in (limits forgetting)")
    version: int = Field(description="the model version it makes")
    resume: Optional[str] = Field(description="the mode the session goes back to when it is done (null: stays paused)")


class _Shown(_Out):
    """What both kinds show of the step the scene draws."""

    id: str
    mode: Mode
    reason: str
    step: int
    episode_index: int
    task: str
    seed: int
    t: float = Field(description="simulated time of the shown step [s]")
    speed: float = Field(description="ego speed [m/s]")
    position: list[float] = Field(description="ego (x, y), world frame [m]")
    heading: float = Field(description="ego heading [rad]")
    driver: str = Field(description="who drove the shown step: rip, person, autopilot, fallback, or the agent's name")
    u: Optional[float] = Field(description="u(y*) of the decision whose plans are shown")
    tau: Optional[float]
    num_candidates: int
    num_members: int
    scores: dict[str, Optional[float]] = Field(description="uncertainty scores beyond u(y*) the decision's row carries")
    model_version: int
    infractions: int = Field(description="infractions in this episode so far")
    infractions_by_kind: dict[str, int]
    events: list[Event] = Field(description="the last 20 events")
    takeover_allowed: bool
    operator: Optional[PilotInfo] = Field(description="who holds the control lock (null: nobody)")
    viewers: int
    picked: Optional[Picked]
    viser_port: Optional[int] = Field(description="the session's 3D scene: /viser-ws/PORT")
    timeline: Timeline
    last_end: Optional[EpisodeEnd]
    adapting: bool


class LiveState(_Shown):
    kind: Literal["live"] = "live"
    agent: str
    planner: str
    query_mode: str
    rate_hz: float
    done: bool
    progress: float = Field(description="route progress, 0..1")
    intervening: bool
    person_took_over: bool
    waiting: bool
    buffer_size: int
    buffer_bytes: int = Field(description="what the AdaRIP buffer's demonstrations hold (rasters, ego, goals, labels), bytes; at most buffer_cap times one's size")
    buffer_cap: Optional[int]
    buffer_policy: Optional[str]
    counters: dict[str, Union[int, float]]
    adapt_error: Optional[str]
    timings: dict[str, float] = Field(description="the last step's split: simulate_ms, plan_ms, draw_ms, record_ms")
    adapt_run: Optional[AdaptRun] = Field(description="AdaRIP's update in progress (the session holds still meanwhile), null when none runs")
    control_seq: int = Field(description="+1 at every change of who drives (takeover, hand-back, query, an answer, an episode's start and end)")
    keep_crashes: bool = Field(description="AdaRIP's buffer keeps a person's decisions that drove into a crash (default: left out; counters.crash_labels counts them)")
    speed_limit: float = Field(description="the speed limit of the lane the car is on [m/s]")
    speed_cap: Optional[float] = Field(description="the fastest a person's throttle drives here [m/s]: the limit plus PersonConfig.speed_margin")
    recording: Optional[str]
    demo: bool
    inspecting: Optional[int] = Field(description="the decision shown instead of the present (a timeline click)")
    demo_tour: Optional[TourState]
    adaptation: Optional[AdaptationEffect] = Field(description="after an update: u on this scene before and after it (null before the first update)")
    plan: Optional[PlanArrays] = Field(None, description="with ?plan=true (the default) on GET and after step: the shown decision's PlanResult")


class ReplayState(_Shown):
    kind: Literal["replay"] = "replay"
    recording: str
    frame: int = Field(description="the shown row of the recording")
    frames: int
    scenes: list[str]
    episode_frames: int
    episode_first_frame: int
    episode_starts: dict[str, int] = Field(description="episode -> its first frame")
    buffer_size: None = None


SessionState = Annotated[Union[LiveState, ReplayState], Field(discriminator="kind")]


