"""Request and response bodies of the HTTP API (pydantic at the edge).

Decisions where DESIGN.md is silent:
- A failed experiment is reported as ``{"experiment_id": ..., "failed": true}`` (``value``
  absent or null); it marks the experiment ``failed`` and is logged but not absorbed.
- ``value`` must be a finite number; NaN and infinities are rejected with 422.
- Unknown fields anywhere in a request body are rejected (422 naming the field).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

MAX_LIMIT = 10_000
DEFAULT_LIMIT = 1_000

ExperimentStatus = Literal["pending", "completed", "failed", "cancelled"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Scope = Literal["read", "propose", "observe", "admin"]
ParameterValue = float | int | str | bool


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# --- requests ---------------------------------------------------------------------------


class ParameterSpec(Strict):
    name: str = Field(min_length=1, max_length=100)
    type: Literal["continuous", "integer", "categorical"] = "continuous"
    low: float | None = None
    high: float | None = None
    log_scale: bool = False
    choices: list[ParameterValue] | None = Field(default=None, min_length=2)


class DesignSpaceSpec(Strict):
    parameters: list[ParameterSpec] = Field(min_length=1, max_length=256)
    candidates: list[dict[str, ParameterValue]] | None = Field(
        default=None, description="a finite pool; proposals then pick from it"
    )


class ObjectiveSpec(Strict):
    name: str = Field(min_length=1, max_length=100)
    goal: Literal["maximize", "minimize"] = "maximize"


class PlannerSpec(Strict):
    particles: int | None = Field(default=None, ge=1, le=65_536)
    depth: int | None = Field(default=None, ge=1, le=256)


class CampaignCreate(Strict):
    name: str = Field(min_length=1, max_length=200)
    agent: str = Field(min_length=1, max_length=64)
    design_space: DesignSpaceSpec
    objective: ObjectiveSpec
    budget: int = Field(ge=1, le=1_000_000, description="planned number of experiments")
    reward: Literal["best_found", "cumulative"] = "best_found"
    planner: PlannerSpec = Field(default_factory=PlannerSpec)
    seed: int | None = Field(default=None, ge=0, lt=2**63)
    project: str | None = Field(default=None, min_length=1, max_length=100)


class ProposalRequest(Strict):
    model_config = ConfigDict(populate_by_name=True)

    count: int = Field(default=1, ge=1, le=1_000)
    particles: int | None = Field(default=None, ge=1, le=65_536)
    depth: int | None = Field(default=None, ge=1, le=256)
    run_async: bool = Field(default=False, alias="async")


class ObservationItem(Strict):
    experiment_id: str | None = Field(default=None, description="a proposed experiment")
    parameters: dict[str, ParameterValue] | None = Field(
        default=None, description="an unsolicited experiment (prior data, manual runs)"
    )
    value: float | None = Field(default=None, description="the measured objective")
    failed: bool = Field(default=False, description="the experiment failed: no value")

    @model_validator(mode="after")
    def _one_target_one_outcome(self) -> ObservationItem:
        if (self.experiment_id is None) == (self.parameters is None):
            raise ValueError("give exactly one of 'experiment_id' and 'parameters'")
        if self.failed and self.value is not None:
            raise ValueError("a failed observation carries no 'value'")
        if not self.failed and self.value is None:
            raise ValueError("'value' is required unless 'failed' is true")
        return self


class ObservationsRequest(Strict):
    observations: list[ObservationItem] = Field(min_length=1, max_length=100_000)


class ApiKeyCreate(Strict):
    name: str = Field(min_length=1, max_length=100)
    project: str = Field(default="default", min_length=1, max_length=100)
    scopes: list[Scope] = Field(min_length=1)


# --- responses --------------------------------------------------------------------------


class AgentOut(BaseModel):
    id: str
    version: str
    description: str
    design_spaces: str


class AgentList(BaseModel):
    agents: list[AgentOut]


class ApiKeyOut(BaseModel):
    id: str
    name: str
    project: str
    scopes: list[Scope]
    created_at: datetime
    key: str = Field(description="the bearer key; shown only in this response")


class ExperimentOut(BaseModel):
    id: str
    number: int
    parameters: dict[str, Any]
    status: ExperimentStatus
    candidate_index: int | None = None
    value: float | None = None
    proposed_by: str
    job_id: str | None = None
    created_at: datetime
    completed_at: datetime | None = None


class ExperimentList(BaseModel):
    experiments: list[ExperimentOut]
    next_cursor: str | None


class Counts(BaseModel):
    pending: int = 0
    completed: int = 0
    failed: int = 0
    cancelled: int = 0


class Best(BaseModel):
    experiment_id: str
    parameters: dict[str, Any]
    value: float


class CampaignOut(BaseModel):
    id: str
    name: str
    project: str
    agent: str
    agent_version: str
    design_space: dict[str, Any]
    objective: dict[str, Any]
    budget: int
    reward: str
    planner: dict[str, Any]
    seed: int
    version: int
    archived: bool
    created_at: datetime
    updated_at: datetime
    counts: Counts
    best: Best | None


class CampaignList(BaseModel):
    campaigns: list[CampaignOut]
    next_cursor: str | None


class ProposalOut(BaseModel):
    experiments: list[ExperimentOut]
    version: int


class JobOut(BaseModel):
    id: str
    campaign_id: str
    kind: str
    status: JobStatus
    result: ProposalOut | None = None
    error: dict[str, Any] | None = Field(default=None, description="problem details")
    attempts: int
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


class ObservationAck(BaseModel):
    seq: int
    experiment_id: str
    status: ExperimentStatus
    value: float | None


class ObservationsOut(BaseModel):
    observations: list[ObservationAck]
    version: int
    step: int


class Diagnostics(BaseModel):
    step: int
    entropy: float
    consecutive_kl: float
    ood_score: float


class Prediction(BaseModel):
    parameters: dict[str, Any]
    mean: float
    std: float


class BeliefOut(Diagnostics):
    campaign_id: str
    agent: str
    agent_version: str
    version: int
    predictions: list[Prediction]


class HistoryEntry(BaseModel):
    seq: int
    experiment_id: str
    parameters: dict[str, Any]
    candidate_index: int | None
    value: float | None
    failed: bool
    received_at: datetime
    belief: Diagnostics


class HistoryList(BaseModel):
    observations: list[HistoryEntry]
    next_cursor: str | None


class Health(BaseModel):
    status: str
