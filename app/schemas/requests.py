"""Request bodies: pydantic models at the edge of the API, with Literal types built from rip_core.names."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator

from rip_core.names import AGENT_NAMES, PLANNER_NAMES, QUERY_MODES

# the request types are built from rip_core's one list of each name
AgentName = Literal[AGENT_NAMES]
PlannerName = Literal[PLANNER_NAMES]
QueryMode = Literal[QUERY_MODES]


#: a recording name, as ``rip_core.recording.safe_child`` accepts it (ASCII letters, digits,
#: ``. _ -``, a letter or digit first, no ``..``), written without look-around so that the
#: OpenAPI's pattern is the server's rule (tests/test_bad_input.py checks the two agree)
NAME_PATTERN = r"^[A-Za-z0-9](?:[A-Za-z0-9_-]|\.[A-Za-z0-9_-])*\.?$"


class SessionCreate(BaseModel):
    """A new session. Defaults give the dashboard's standard view (RIP-WCM, 80 sampled
    candidates at K = 5, a person as AdaRIP's expert)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    task: str = Field("Town-v0", description="task id (`rip tasks` lists them); unknown -> 404")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    agent: AgentName = "rip-wcm"
    operator: Optional[str] = Field(None, description="aggregation operator override: single, bcm, ma, wcm, cvar(a), mean_var(l)")
    planner: PlannerName = "sample"
    K: Optional[int] = Field(None, ge=1, le=64, description="ensemble members used (default: all of the model's); at most the loaded ensemble's size, which the OpenAPI states as the maximum")
    tau: Optional[float] = Field(None, ge=0.0, allow_inf_nan=False, description="AdaRIP query threshold on u(y*) (default: calibrated for the planner, rip_core.adarip.DEFAULT_TAUS; the gradient planner's for others)")
    query: QueryMode = "human"
    rate_hz: float = Field(5.0, ge=0.1, le=60.0, allow_inf_nan=False, description="decisions per second when running (5 = real time)")
    samples_per_member: int = Field(16, ge=1, le=256)
    adapt_steps: int = Field(60, ge=1, le=2000)
    name: Optional[str] = Field(None, max_length=128, pattern=NAME_PATTERN, description="recording folder name: ASCII letters, digits, '.', '_', '-'; starts with a letter or digit; no '..'")
    record: bool = True

    @field_validator("operator")
    @classmethod
    def _op(cls, v):
        if v is None:
            return v
        from rip_core.plan.aggregate import parse_operator

        try:
            return str(parse_operator(v))
        except (ValueError, TypeError) as e:
            raise ValueError(str(e)) from None


class StepRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    n: int = Field(1, ge=1, le=500, description="decisions to advance")


class RunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    rate_hz: Optional[float] = Field(None, ge=0.1, le=60.0, allow_inf_nan=False)


class ResetRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    seed: Optional[int] = Field(None, ge=0, le=2**31 - 1)
    task: Optional[str] = None


class ControlInput(BaseModel):
    """A person's command: throttle in [-1, 1] (negative brakes), steer in [-1, 1]
    (positive turns left on the dashboard)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    throttle: float = Field(..., ge=-1.0, le=1.0, allow_inf_nan=False)
    steer: float = Field(..., ge=-1.0, le=1.0, allow_inf_nan=False)


class PickRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    x: float = Field(..., allow_inf_nan=False)
    y: float = Field(..., allow_inf_nan=False)


class SeekRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    frame: int = Field(..., ge=0)


class DemoRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    seconds: float = Field(25.0, gt=0.0, le=600.0, allow_inf_nan=False, description="simulated seconds on each demo task")
    run: bool = True
