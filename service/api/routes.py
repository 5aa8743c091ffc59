"""The /v1 routes. Each handler authorises, calls one service function and returns."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse

from agents.registry import agent_ids, get_agent
from service import campaigns, jobs
from service.api.deps import (
    Admin,
    IdempotencyKey,
    Limit,
    Observer,
    Proposer,
    Reader,
    RuntimeDep,
    idempotent,
)
from service.errors import Problem
from service.schemas import (
    AgentList,
    ApiKeyCreate,
    ApiKeyOut,
    BeliefOut,
    CampaignCreate,
    CampaignList,
    CampaignOut,
    ExperimentList,
    ExperimentOut,
    ExperimentStatus,
    HistoryList,
    JobOut,
    ObservationsOut,
    ObservationsRequest,
    ProposalOut,
    ProposalRequest,
)
from service.security import create_key

router = APIRouter(prefix="/v1")
PROBLEM = {"description": "problem details (RFC 9457)", "content": {"application/problem+json": {}}}
# 400: a body that is not even readable (e.g. not UTF-8), which FastAPI refuses itself.
ERRORS: dict[int | str, dict[str, Any]] = {
    code: PROBLEM for code in (400, 401, 403, 404, 409, 413, 422, 429)
}


@router.get("/agents", response_model=AgentList, tags=["agents"], responses=ERRORS)
def list_agents(_: Reader) -> dict[str, Any]:
    agents = [get_agent(agent_id) for agent_id in agent_ids()]
    return {
        "agents": [
            {
                "id": a.id,
                "version": a.version,
                "description": a.description,
                "design_spaces": a.design_spaces,
            }
            for a in agents
        ]
    }


@router.post(
    "/api-keys", response_model=ApiKeyOut, status_code=201, tags=["keys"], responses=ERRORS
)
def create_api_key(body: ApiKeyCreate, runtime: RuntimeDep, _: Admin) -> dict[str, Any]:
    with runtime.db.write() as session:
        row, key = create_key(session, body.name, body.project, list(body.scopes))
        return {
            "id": row.id,
            "name": row.name,
            "project": body.project,
            "scopes": row.scopes,
            "created_at": row.created_at,
            "key": key,
        }


@router.post(
    "/campaigns", response_model=CampaignOut, status_code=201, tags=["campaigns"], responses=ERRORS
)
def create_campaign(
    body: CampaignCreate,
    request: Request,
    runtime: RuntimeDep,
    principal: Proposer,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return idempotent(
        runtime,
        principal,
        request,
        idempotency_key,
        body,
        lambda claim: campaigns.create_campaign(runtime.db, principal, body, claim),
        201,
    )


@router.get("/campaigns", response_model=CampaignList, tags=["campaigns"], responses=ERRORS)
def list_campaigns(
    runtime: RuntimeDep,
    principal: Reader,
    limit: Limit,
    cursor: str | None = None,
    include_archived: bool = False,
) -> dict[str, Any]:
    return campaigns.list_campaigns(runtime.db, principal, limit, cursor, include_archived)


@router.get(
    "/campaigns/{campaign_id}", response_model=CampaignOut, tags=["campaigns"], responses=ERRORS
)
def get_campaign(campaign_id: str, runtime: RuntimeDep, principal: Reader) -> dict[str, Any]:
    return campaigns.get_campaign(runtime.db, principal, campaign_id)


@router.delete(
    "/campaigns/{campaign_id}", response_model=CampaignOut, tags=["campaigns"], responses=ERRORS
)
def archive_campaign(campaign_id: str, runtime: RuntimeDep, principal: Proposer) -> dict[str, Any]:
    """Archive: the campaign and its data are kept, new proposals and results refused."""
    return campaigns.archive_campaign(runtime.db, principal, campaign_id)


@router.post(
    "/campaigns/{campaign_id}/proposals",
    response_model=ProposalOut,
    status_code=201,
    tags=["proposals"],
    responses={**ERRORS, 202: {"model": JobOut, "description": "with async: the queued job"}},
)
def propose(
    campaign_id: str,
    body: ProposalRequest,
    request: Request,
    runtime: RuntimeDep,
    principal: Proposer,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    if body.run_async:

        def action(claim):
            out = jobs.enqueue_proposal(
                runtime.db,
                principal,
                campaign_id,
                body,
                runtime.settings.uses_procrastinate,
                claim,
            )
            if runtime.worker is not None:
                runtime.worker.notify()
            return out

        response = idempotent(runtime, principal, request, idempotency_key, body, action, 202)
        if response.status_code == 202:
            response.headers["Location"] = f"/v1/jobs/{json.loads(response.body)['id']}"
        return response
    return idempotent(
        runtime,
        principal,
        request,
        idempotency_key,
        body,
        lambda claim: campaigns.propose(
            runtime.db,
            campaign_id,
            body,
            proposed_by=principal.name,
            project_id=campaigns.scope_of(principal),
            claim=claim,
        ),
        201,
    )


@router.post(
    "/campaigns/{campaign_id}/observations",
    response_model=ObservationsOut,
    tags=["observations"],
    responses=ERRORS,
)
def observe(
    campaign_id: str,
    body: ObservationsRequest,
    request: Request,
    runtime: RuntimeDep,
    principal: Observer,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return idempotent(
        runtime,
        principal,
        request,
        idempotency_key,
        body,
        lambda claim: campaigns.observe(
            runtime.db, principal, campaign_id, body.observations, claim
        ),
        200,
    )


@router.get(
    "/campaigns/{campaign_id}/experiments",
    response_model=ExperimentList,
    tags=["experiments"],
    responses=ERRORS,
)
def list_experiments(
    campaign_id: str,
    runtime: RuntimeDep,
    principal: Reader,
    limit: Limit,
    status: ExperimentStatus | None = None,
    cursor: str | None = None,
) -> dict[str, Any]:
    return campaigns.list_experiments(runtime.db, principal, campaign_id, status, limit, cursor)


@router.post(
    "/campaigns/{campaign_id}/experiments/{experiment_id}/cancel",
    response_model=ExperimentOut,
    tags=["experiments"],
    responses=ERRORS,
)
def cancel_experiment(
    campaign_id: str, experiment_id: str, runtime: RuntimeDep, principal: Proposer
) -> dict[str, Any]:
    return campaigns.cancel_experiment(runtime.db, principal, campaign_id, experiment_id)


def _parse_at(at: str | None) -> list[dict[str, Any]]:
    if at is None:
        return []
    try:
        points = json.loads(at)
    except ValueError:
        points = None
    if not isinstance(points, list) or not all(isinstance(p, dict) for p in points):
        raise Problem(
            422,
            "invalid-query",
            'at: must be a JSON list of parameter objects, e.g. [{"temperature": 300}]',
            field="at",
        )
    if len(points) > 10_000:
        raise Problem(422, "invalid-query", "at: at most 10000 points", field="at")
    return points


@router.get(
    "/campaigns/{campaign_id}/belief", response_model=BeliefOut, tags=["belief"], responses=ERRORS
)
def get_belief(
    campaign_id: str,
    runtime: RuntimeDep,
    principal: Reader,
    at: Annotated[
        str | None,
        Query(
            description="JSON list of parameter objects at which to "
            'predict, e.g. [{"x": 0.5}] (URL-encoded)'
        ),
    ] = None,
) -> dict[str, Any]:
    return campaigns.belief(runtime.db, principal, campaign_id, _parse_at(at))


@router.get(
    "/campaigns/{campaign_id}/history",
    response_model=HistoryList,
    tags=["belief"],
    responses=ERRORS,
)
def get_history(
    campaign_id: str,
    runtime: RuntimeDep,
    principal: Reader,
    limit: Limit,
    cursor: str | None = None,
) -> dict[str, Any]:
    return campaigns.history(runtime.db, principal, campaign_id, limit, cursor)


@router.get("/jobs/{job_id}", response_model=JobOut, tags=["jobs"], responses=ERRORS)
def get_job(job_id: str, runtime: RuntimeDep, principal: Reader) -> dict[str, Any]:
    return jobs.get_job(runtime.db, principal, job_id)


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, tags=["jobs"], responses=ERRORS)
def cancel_job(job_id: str, runtime: RuntimeDep, principal: Proposer) -> dict[str, Any]:
    return jobs.cancel_job(runtime.db, principal, job_id)
