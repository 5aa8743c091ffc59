"""Campaign repository and service functions: all that routers and job workers do to
campaigns, experiments, the observation log and belief snapshots.

Every write runs in one ``Database.write`` transaction that locks the campaign row and
bumps its version; validation happens before the first write, so a rejected request
changes nothing."""

from __future__ import annotations

import functools
import secrets
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, NoReturn

import numpy as np
from sqlalchemy import Row, Select, Update, bindparam, func, insert, select, tuple_, update
from sqlalchemy.orm import Session, undefer

from agents.base import (
    Agent,
    Belief,
    PlanningBudget,
    Proposal,
    configure_belief,
    dumps_belief,
    loads_belief,
)
from agents.registry import agent_ids, get_agent
from agents.space import DesignSpace, DesignSpaceError, Objective
from service import executor, metrics
from service.db import Database, bump, bump_where
from service.errors import Problem
from service.idempotency import Claim
from service.models import (
    BeliefSnapshot,
    Campaign,
    Experiment,
    Job,
    Observation,
    Project,
    new_id,
    utcnow,
)
from service.pagination import decode_cursor, encode_cursor
from service.schemas import (
    CampaignCreate,
    CampaignOut,
    Diagnostics,
    ExperimentOut,
    HistoryList,
    ObservationItem,
    ProposalRequest,
)
from service.security import Principal, get_or_create_project

MEASURED = ("completed",)  # with "pending": pool candidates never proposed again
_IN_CHUNK = 1_000


@dataclass(frozen=True)
class Setup:
    """The immutable part of a campaign, built once per process."""

    space: DesignSpace
    objective: Objective
    agent: Agent


_setups: dict[tuple[str, str], Setup] = {}
_setups_lock = threading.Lock()


def resolve_agent(agent_id: str) -> Agent:
    try:
        return get_agent(agent_id)
    except KeyError:
        raise Problem(
            422,
            "unknown-agent",
            f"agent: {agent_id!r} is not hosted; hosted: {agent_ids()}",
            field="agent",
        ) from None


def build_space(design_space: dict[str, Any]) -> DesignSpace:
    try:
        return DesignSpace.build(design_space["parameters"], design_space.get("candidates"))
    except DesignSpaceError as err:
        raise Problem(422, "invalid-design-space", str(err), field=err.field) from None


def setup_of(campaign: Campaign) -> Setup:
    key = (campaign.id, campaign.agent_id)
    with _setups_lock:
        found = _setups.get(key)
    if found is None:
        found = Setup(
            build_space(campaign.design_space),
            Objective(**campaign.objective),
            resolve_agent(campaign.agent_id),
        )
        with _setups_lock:
            _setups[key] = found
    return found


# --- reading -----------------------------------------------------------------------------


@functools.cache
def _for_campaign(stmt: Select, by_project: bool, lock: bool) -> Select:
    """``stmt`` (a module constant) for one campaign (``:campaign``), in one project
    (``:project``) if asked. Built once per shape, like ``db.bump_where``'s: building the
    ``where`` clauses and their cache keys on every call was a fifth of a propose+cancel
    cycle's CPU on its request thread."""
    stmt = stmt.where(Campaign.id == bindparam("campaign"))
    if by_project:
        stmt = stmt.where(Campaign.project_id == bindparam("project"))
    return stmt.with_for_update() if lock else stmt


def _campaign_row(
    session: Session, stmt: Select, campaign_id: str, project_id: str | None, lock: bool
) -> Row:
    """The row of ``stmt`` (a select of the campaign first) for this campaign, in this
    project if given; 404 if none."""
    by_project = project_id is not None
    parameters = {"campaign": campaign_id} | ({"project": project_id} if by_project else {})
    row = session.execute(_for_campaign(stmt, by_project, lock), parameters).one_or_none()
    if row is None:
        raise Problem(404, "campaign-not-found", f"no campaign {campaign_id!r}")
    return row


_CAMPAIGN = select(Campaign)


def _find(session: Session, campaign_id: str, project_id: str | None, lock: bool) -> Campaign:
    return _campaign_row(session, _CAMPAIGN, campaign_id, project_id, lock)[0]


def scope_of(principal: Principal) -> str | None:
    """The project a key is confined to; ``None`` for the admin, who sees all."""
    return None if principal.is_admin else principal.project_id


def visible(session: Session, principal: Principal, campaign_id: str) -> Campaign:
    return _find(session, campaign_id, scope_of(principal), lock=False)


def _refuse_archived(campaign: Campaign) -> None:
    if campaign.archived:
        raise Problem(409, "campaign-archived", f"campaign {campaign.id!r} is archived")


def writable(session: Session, campaign_id: str, project_id: str | None) -> Campaign:
    campaign = _find(session, campaign_id, project_id, lock=True)
    _refuse_archived(campaign)
    return campaign


@dataclass(frozen=True)
class CampaignState:
    """A campaign with what planning and ingestion read beside it."""

    campaign: Campaign
    snapshot: BeliefSnapshot | None
    last_number: int  # of its experiments, 0 before the first


_LAST_NUMBER = (
    select(func.coalesce(func.max(Experiment.number), 0))
    .where(Experiment.campaign_id == Campaign.id)
    .scalar_subquery()
)
_STATE = select(Campaign, BeliefSnapshot, _LAST_NUMBER).outerjoin(
    BeliefSnapshot, BeliefSnapshot.campaign_id == Campaign.id
)
# The same without the campaign's columns, for a campaign already read (and locked).
_BESIDE = (
    select(BeliefSnapshot, _LAST_NUMBER)
    .select_from(Campaign)
    .outerjoin(BeliefSnapshot, BeliefSnapshot.campaign_id == Campaign.id)
    .where(Campaign.id == bindparam("campaign"))
)


def campaign_state(
    session: Session, campaign_id: str, project_id: str | None, *, for_write: bool
) -> CampaignState:
    """The three in one statement: as three round trips they took 30% of a proposal's time
    on its request thread. ``for_write`` first locks the campaign, in a statement of its own
    (on PostgreSQL a statement reads as of its start, before any wait for the lock), and
    refuses an archived one; the second statement then reads only what is beside it."""
    if for_write:
        campaign = writable(session, campaign_id, project_id)
        snapshot, last_number = session.execute(_BESIDE, {"campaign": campaign_id}).one()
        return CampaignState(campaign, snapshot, last_number)
    campaign, snapshot, last_number = _campaign_row(
        session, _STATE, campaign_id, project_id, lock=False
    )
    return CampaignState(campaign, snapshot, last_number)


def experiment_out(e: Experiment | Row | dict[str, Any]) -> dict[str, Any]:
    return ExperimentOut.model_validate(e, from_attributes=True).model_dump(mode="json")


def campaign_out(session: Session, c: Campaign) -> dict[str, Any]:
    counts = {status: 0 for status in ("pending", "completed", "failed", "cancelled")}
    counts |= dict(
        session.execute(
            select(Experiment.status, func.count())
            .where(Experiment.campaign_id == c.id)
            .group_by(Experiment.status)
        ).all()
    )
    order = Experiment.value.desc() if c.objective["goal"] == "maximize" else Experiment.value
    best = session.scalars(
        select(Experiment)
        .where(Experiment.campaign_id == c.id, Experiment.status == "completed")
        .order_by(order, Experiment.number)
        .limit(1)
    ).first()
    return CampaignOut(
        id=c.id,
        name=c.name,
        project=session.get(Project, c.project_id).name,
        agent=c.agent_id,
        agent_version=c.agent_version,
        design_space=c.design_space,
        objective=c.objective,
        budget=c.budget,
        reward=c.reward,
        planner=c.planner,
        seed=c.seed,
        version=c.version,
        archived=c.archived,
        created_at=c.created_at,
        updated_at=c.updated_at,
        counts=counts,
        best=None
        if best is None
        else {
            "experiment_id": best.id,
            "parameters": best.parameters,
            "value": best.value,
        },
    ).model_dump(mode="json")


def get_campaign(db: Database, principal: Principal, campaign_id: str) -> dict[str, Any]:
    with db.read() as session:
        return campaign_out(session, visible(session, principal, campaign_id))


def _page(session: Session, stmt: Select, limit: int) -> tuple[list[Any], bool]:
    rows = list(session.scalars(stmt.limit(limit + 1)))
    return rows[:limit], len(rows) > limit


def list_campaigns(
    db: Database, principal: Principal, limit: int, cursor: str | None, archived: bool
) -> dict[str, Any]:
    after = decode_cursor(cursor, 2)
    # every row's answer holds its design space: one query, not one per row
    stmt = select(Campaign).options(undefer(Campaign.design_space))
    stmt = stmt.order_by(Campaign.created_at, Campaign.id)
    if scope_of(principal) is not None:
        stmt = stmt.where(Campaign.project_id == principal.project_id)
    if not archived:
        stmt = stmt.where(Campaign.archived.is_(False))
    if after is not None:
        stamp = datetime.fromisoformat(after[0])
        stmt = stmt.where(tuple_(Campaign.created_at, Campaign.id) > tuple_(stamp, after[1]))
    with db.read() as session:
        rows, more = _page(session, stmt, limit)
        items = [campaign_out(session, c) for c in rows]
    last = rows[-1] if rows else None
    next_cursor = encode_cursor(last.created_at.isoformat(), last.id) if more else None
    return {"campaigns": items, "next_cursor": next_cursor}


def list_experiments(
    db: Database,
    principal: Principal,
    campaign_id: str,
    status: str | None,
    limit: int,
    cursor: str | None,
) -> dict[str, Any]:
    after = decode_cursor(cursor, 1)
    with db.read() as session:
        campaign = visible(session, principal, campaign_id)
        stmt = (
            select(Experiment)
            .where(Experiment.campaign_id == campaign.id)
            .order_by(Experiment.number)
        )
        if status is not None:
            stmt = stmt.where(Experiment.status == status)
        if after is not None:
            stmt = stmt.where(Experiment.number > int(after[0]))
        rows, more = _page(session, stmt, limit)
    return {
        "experiments": [experiment_out(e) for e in rows],
        "next_cursor": encode_cursor(rows[-1].number) if more else None,
    }


def history(
    db: Database, principal: Principal, campaign_id: str, limit: int, cursor: str | None
) -> dict[str, Any]:
    after = decode_cursor(cursor, 1)
    with db.read() as session:
        campaign = visible(session, principal, campaign_id)
        stmt = (
            select(Observation)
            .where(Observation.campaign_id == campaign.id)
            .order_by(Observation.seq)
        )
        if after is not None:
            stmt = stmt.where(Observation.seq > int(after[0]))
        rows, more = _page(session, stmt, limit)
    entries = [
        {
            "seq": o.seq,
            "experiment_id": o.experiment_id,
            "parameters": o.parameters,
            "candidate_index": o.candidate_index,
            "value": o.value,
            "failed": o.failed,
            "received_at": o.received_at,
            "belief": {
                "step": o.step,
                "entropy": o.entropy,
                "consecutive_kl": o.consecutive_kl,
                "ood_score": o.ood_score,
            },
        }
        for o in rows
    ]
    cursor_out = encode_cursor(rows[-1].seq) if more else None
    return HistoryList(observations=entries, next_cursor=cursor_out).model_dump(mode="json")


# --- beliefs -----------------------------------------------------------------------------


def absorb(setup: Setup, belief: Belief, parameters: dict[str, Any], value: float) -> Belief:
    """One logged observation into the belief; ingestion and replay both go through here."""
    x = setup.space.encode(parameters)
    return executor.run(setup.agent.update, setup.space, belief, x, setup.objective.to_frame(value))


def _log(session: Session, campaign_id: str) -> Sequence[Observation]:
    return session.scalars(
        select(Observation).where(Observation.campaign_id == campaign_id).order_by(Observation.seq)
    ).all()


def initial_belief(setup: Setup, campaign: Campaign) -> Belief:
    """The agent's prior belief, told the campaign's budget and reward mode."""
    belief = executor.run(setup.agent.init_belief, setup.space, campaign.seed)
    return configure_belief(belief, campaign.budget, campaign.reward)[0]


def rebuild_belief(session: Session, campaign: Campaign, setup: Setup) -> tuple[Belief, int, int]:
    """The belief from the log alone: (belief, step, seq)."""
    belief = initial_belief(setup, campaign)
    step = seq = 0
    for entry in _log(session, campaign.id):
        seq = entry.seq
        if not entry.failed:
            belief = absorb(setup, belief, entry.parameters, entry.value)
            step += 1
    return belief, step, seq


def load_belief(
    session: Session, campaign: Campaign, setup: Setup, snapshot: BeliefSnapshot | None = None
) -> tuple[Belief, int, int]:
    """The snapshot (read here unless given), or a replay of the log when the agent's
    version changed since."""
    if snapshot is None:
        snapshot = session.get(BeliefSnapshot, campaign.id)
    if snapshot is not None and snapshot.agent_version == setup.agent.version:
        return loads_belief(snapshot.belief), snapshot.step, snapshot.seq
    return rebuild_belief(session, campaign, setup)


def save_belief(
    session: Session, campaign_id: str, setup: Setup, belief: Belief, step: int, seq: int
) -> None:
    snapshot = session.get(BeliefSnapshot, campaign_id)
    if snapshot is None:
        snapshot = BeliefSnapshot(campaign_id=campaign_id)
        session.add(snapshot)
    snapshot.step, snapshot.seq = step, seq
    snapshot.agent_version = setup.agent.version
    snapshot.belief = dumps_belief(belief)
    snapshot.updated_at = utcnow()


def diagnostics(setup: Setup, belief: Belief, at: np.ndarray) -> Diagnostics:
    summary = executor.run(setup.agent.summarize, setup.space, belief, at[None])
    return Diagnostics(
        step=summary.step,
        entropy=float(summary.entropy),
        consecutive_kl=float(summary.consecutive_kl),
        ood_score=float(summary.ood_score),
    )


def belief(
    db: Database, principal: Principal, campaign_id: str, at: list[dict[str, Any]]
) -> dict[str, Any]:
    with db.read() as session:
        campaign = visible(session, principal, campaign_id)
        setup = setup_of(campaign)
        current, _, _ = load_belief(session, campaign, setup)
        version = campaign.version
    space = setup.space
    query = (
        np.stack([_encode(space, p, f"at[{i}]") for i, p in enumerate(at)])
        if at
        else (np.zeros((0, space.frame_dim)))
    )
    summary = executor.run(setup.agent.summarize, space, current, query)
    predictions = [
        {"parameters": p, "mean": setup.objective.from_frame(float(m)), "std": float(s)}
        for p, m, s in zip(at, np.asarray(summary.mean), np.asarray(summary.std), strict=True)
    ]
    return {
        "campaign_id": campaign_id,
        "agent": setup.agent.id,
        "agent_version": setup.agent.version,
        "version": version,
        "step": summary.step,
        "entropy": float(summary.entropy),
        "consecutive_kl": float(summary.consecutive_kl),
        "ood_score": float(summary.ood_score),
        "predictions": predictions,
    }


@dataclass(frozen=True)
class ReplayReport:
    campaign_id: str
    step: int
    stored_step: int
    identical: bool
    max_abs_diff: float


def replay(db: Database, campaign_id: str) -> ReplayReport:
    """Rebuild the belief from the log and compare it with the stored snapshot."""
    with db.read() as session:
        campaign = _find(session, campaign_id, None, lock=False)
        setup = setup_of(campaign)
        rebuilt, step, _ = rebuild_belief(session, campaign, setup)
        snapshot = session.get(BeliefSnapshot, campaign_id)
        stored = loads_belief(snapshot.belief) if snapshot else {}
        stored_step = snapshot.step if snapshot else -1
    same_keys = set(rebuilt) == set(stored)
    shapes = same_keys and all(np.shape(rebuilt[k]) == np.shape(stored[k]) for k in rebuilt)
    diff = (
        max(
            (float(np.max(np.abs(rebuilt[k] - stored[k]), initial=0.0)) for k in rebuilt),
            default=0.0,
        )
        if shapes
        else float("inf")
    )
    identical = shapes and all(np.array_equal(rebuilt[k], stored[k]) for k in rebuilt)
    return ReplayReport(campaign_id, step, stored_step, identical and step == stored_step, diff)


# --- writing -----------------------------------------------------------------------------


def create_campaign(
    db: Database, principal: Principal, body: CampaignCreate, claim: Claim | None = None
) -> dict[str, Any]:
    project = body.project or principal.project
    if not principal.is_admin and project != principal.project:
        raise Problem(
            403,
            "forbidden-project",
            f"project: this key belongs to project {principal.project!r}",
            field="project",
        )
    agent = resolve_agent(body.agent)
    design_space = body.design_space.model_dump(exclude_none=True)
    space = build_space(design_space)
    reason = agent.unsupported_reason(space)
    if reason is not None:
        raise Problem(
            422,
            "unsupported-design-space",
            f"agent: {agent.id} cannot run this design space: {reason}",
            field="agent",
        )
    seed = body.seed if body.seed is not None else secrets.randbelow(2**31)
    with db.write() as session:
        if claim:
            claim.check(session)
        campaign = Campaign(
            project_id=get_or_create_project(session, project).id,
            name=body.name,
            agent_id=agent.id,
            agent_version=agent.version,
            design_space=design_space,
            objective=body.objective.model_dump(),
            budget=body.budget,
            reward=body.reward,
            planner=body.planner.model_dump(exclude_none=True),
            seed=seed,
            version=0,
            archived=False,
        )
        session.add(campaign)
        session.flush()
        setup = Setup(space, Objective(**campaign.objective), agent)
        save_belief(session, campaign.id, setup, initial_belief(setup, campaign), 0, 0)
        out = campaign_out(session, campaign)
        if claim:
            claim.take(session, 201, out)
    return out


def archive_campaign(db: Database, principal: Principal, campaign_id: str) -> dict[str, Any]:
    with db.write() as session:
        campaign = _find(session, campaign_id, scope_of(principal), lock=True)
        if not campaign.archived:
            campaign.archived = True
            bump(campaign)
        return campaign_out(session, campaign)


@dataclass
class PlanningInputs:
    belief: Belief
    pending: np.ndarray  # [P, frame_dim]
    excluded: np.ndarray | None  # [N] for pools
    last_number: int  # still the last experiment's number when the version is unchanged


def _encode(space: DesignSpace, parameters: dict[str, Any], where: str) -> np.ndarray:
    try:
        return space.encode(parameters, where)
    except DesignSpaceError as err:
        raise Problem(422, "invalid-parameters", str(err), field=err.field) from None


_PENDING = (
    select(Experiment.parameters)
    .where(Experiment.campaign_id == bindparam("campaign"), Experiment.status == "pending")
    .order_by(Experiment.number)
)
_USED_CANDIDATES = select(Experiment.candidate_index).where(
    Experiment.campaign_id == bindparam("campaign"),
    Experiment.status.in_(("pending", *MEASURED)),
    Experiment.candidate_index.is_not(None),
)


def _planning_inputs(session: Session, state: CampaignState, setup: Setup) -> PlanningInputs:
    campaign = state.campaign
    current, _, _ = load_belief(session, campaign, setup, state.snapshot)
    space = setup.space
    pending = session.scalars(_PENDING, {"campaign": campaign.id}).all()
    frames = (
        np.stack([space.encode(p) for p in pending])
        if pending
        else (np.zeros((0, space.frame_dim)))
    )
    excluded = None
    if space.is_pool:
        excluded = np.zeros(len(space.pool), dtype=bool)
        used = session.scalars(_USED_CANDIDATES, {"campaign": campaign.id}).all()
        excluded[np.asarray(used, dtype=int)] = True
    return PlanningInputs(current, frames, excluded, state.last_number)


def _plan(campaign: Campaign, setup: Setup, inputs: PlanningInputs, request: ProposalRequest):
    if inputs.excluded is not None:
        free = int((~inputs.excluded).sum())
        if request.count > free:
            raise Problem(
                409,
                "pool-exhausted",
                f"count: only {free} candidates of the pool are neither measured nor pending; "
                f"{request.count} requested",
                field="count",
                available=free,
            )
    budget = PlanningBudget(
        particles=request.particles or campaign.planner.get("particles"),
        depth=request.depth or campaign.planner.get("depth"),
    )
    key = executor.planning_key(campaign.seed, campaign.version)
    return executor.plan(
        setup.agent,
        setup.space,
        inputs.belief,
        inputs.pending,
        request.count,
        budget,
        key,
        inputs.excluded,
    )


_INSERT_EXPERIMENTS = insert(Experiment.__table__)


def _write_proposal(
    session: Session,
    campaign_id: str,
    setup: Setup,
    proposal: Proposal,
    number: int,
    proposed_by: str,
    job_id: str | None,
) -> list[dict[str, Any]]:
    """The proposed experiments' rows, numbered from ``number``, inserted with one Core
    statement (the ORM's unit of work cost more than the insert itself)."""
    space = setup.space
    now = utcnow()
    rows = []
    for i, point in enumerate(proposal.points):
        index = None if proposal.candidate_index is None else int(proposal.candidate_index[i])
        parameters = dict(space.candidates[index]) if index is not None else space.decode(point)
        rows.append(
            {
                "id": new_id(),
                "campaign_id": campaign_id,
                "number": number + i,
                "parameters": parameters,
                "candidate_index": index,
                "status": "pending",
                "value": None,
                "proposed_by": proposed_by,
                "job_id": job_id,
                "created_at": now,
                "completed_at": None,
            }
        )
    session.execute(_INSERT_EXPERIMENTS, rows)
    return rows


class JobGone(Exception):
    """The job was cancelled or already finished: its result must not be written."""


def propose(
    db: Database,
    campaign_id: str,
    request: ProposalRequest,
    *,
    proposed_by: str,
    project_id: str | None,
    job_id: str | None = None,
    claim: Claim | None = None,
) -> dict[str, Any]:
    """Plan outside the lock, then write under it. The bump finds the version read only if
    no writer came in between, so what was read (the pending experiments, the last number)
    still holds; otherwise plan again under the lock (no pending slot is handed out twice)."""
    with executor.arriving(), db.read() as session:
        if claim:
            claim.check(session)
        state = campaign_state(session, campaign_id, project_id, for_write=False)
        campaign = state.campaign
        setup = setup_of(campaign)
        seen = campaign.version
        inputs = _planning_inputs(session, state, setup)
    proposal = _plan(campaign, setup, inputs, request)
    with db.write() as session:
        version = bump_where(session, campaign_id, version=seen)
        if version is None:  # another writer came first (or archived it): plan again
            state = campaign_state(session, campaign_id, project_id, for_write=True)
            inputs = _planning_inputs(session, state, setup)
            proposal = _plan(state.campaign, setup, inputs, request)
            version = bump(state.campaign)
        job = None
        if job_id is not None:
            job = session.get(Job, job_id, with_for_update=True)
            if job is None or job.status != "running":
                raise JobGone(job_id)
        number = inputs.last_number + 1
        rows = _write_proposal(session, campaign_id, setup, proposal, number, proposed_by, job_id)
        out = {"experiments": [experiment_out(e) for e in rows], "version": version}
        if job is not None:
            job.status, job.result, job.finished_at = "succeeded", out, utcnow()
        if claim:
            claim.take(session, 201, out)
    return out


@dataclass
class _Checked:
    item: ObservationItem
    experiment: Experiment | None
    parameters: dict[str, Any]
    candidate_index: int | None


def _pool_index(space: DesignSpace, frame: np.ndarray) -> int | None:
    if not space.is_pool:
        return None
    hits = np.flatnonzero(np.all(np.isclose(space.pool, frame, rtol=0, atol=1e-12), axis=1))
    return int(hits[0]) if len(hits) else None


_EXPERIMENTS_BY_ID = select(Experiment).where(
    Experiment.campaign_id == bindparam("campaign"),
    Experiment.id.in_(bindparam("ids", expanding=True)),
)


def _check_observations(
    session: Session, campaign: Campaign, setup: Setup, items: list[ObservationItem]
) -> list[_Checked]:
    """Everything that can be wrong with a batch, found before anything is written."""
    ids = [it.experiment_id for it in items if it.experiment_id is not None]
    seen: set[str] = set()
    for i, it in enumerate(items):
        if it.experiment_id is not None:
            if it.experiment_id in seen:
                raise Problem(
                    422,
                    "duplicate-experiment",
                    f"observations[{i}].experiment_id: appears twice in this request",
                    field=f"observations[{i}].experiment_id",
                )
            seen.add(it.experiment_id)
    found: dict[str, Experiment] = {}
    for start in range(0, len(ids), _IN_CHUNK):
        chunk = ids[start : start + _IN_CHUNK]
        chosen = session.scalars(_EXPERIMENTS_BY_ID, {"campaign": campaign.id, "ids": chunk})
        found.update((e.id, e) for e in chosen)
    checked = []
    for i, it in enumerate(items):
        where = f"observations[{i}]"
        if it.experiment_id is None:
            frame = _encode(setup.space, it.parameters, f"{where}.parameters")
            checked.append(_Checked(it, None, dict(it.parameters), _pool_index(setup.space, frame)))
            continue
        experiment = found.get(it.experiment_id)
        if experiment is None:
            raise Problem(
                422,
                "unknown-experiment",
                f"{where}.experiment_id: no experiment {it.experiment_id!r} in this campaign",
                field=f"{where}.experiment_id",
            )
        if experiment.status in ("completed", "failed"):
            raise Problem(
                409,
                "already-completed",
                f"{where}.experiment_id: experiment {experiment.id} is already {experiment.status}",
                field=f"{where}.experiment_id",
                experiment=experiment_out(experiment),
            )
        checked.append(_Checked(it, experiment, experiment.parameters, experiment.candidate_index))
    return checked


def observe(
    db: Database,
    principal: Principal,
    campaign_id: str,
    items: list[ObservationItem],
    claim: Claim | None = None,
) -> dict[str, Any]:
    """Results in any order; unsolicited ones become completed experiments. The log append
    and the new belief snapshot commit together."""
    with db.write() as session:
        state = campaign_state(session, campaign_id, scope_of(principal), for_write=True)
        campaign = state.campaign
        if claim:
            claim.check(session)
        setup = setup_of(campaign)
        checked = _check_observations(session, campaign, setup, items)
        current, step, seq = load_belief(session, campaign, setup, state.snapshot)
        number = state.last_number + 1
        now = utcnow()
        acks, diag = [], None
        for c in checked:
            experiment = c.experiment
            if experiment is None:
                experiment = Experiment(
                    id=new_id(),  # known now: the log row below needs no flush
                    campaign_id=campaign.id,
                    number=number,
                    parameters=c.parameters,
                    candidate_index=c.candidate_index,
                    proposed_by=f"observed:{principal.name}",
                    created_at=now,
                )
                number += 1
                session.add(experiment)
            experiment.status = "failed" if c.item.failed else "completed"
            experiment.value = c.item.value
            experiment.completed_at = now
            frame = setup.space.encode(c.parameters)
            if not c.item.failed:
                current = absorb(setup, current, c.parameters, c.item.value)
                step += 1
                diag = diagnostics(setup, current, frame)
            elif diag is None:
                diag = diagnostics(setup, current, frame)
            seq += 1
            session.add(
                Observation(
                    campaign_id=campaign.id,
                    seq=seq,
                    experiment_id=experiment.id,
                    parameters=c.parameters,
                    candidate_index=c.candidate_index,
                    value=c.item.value,
                    failed=c.item.failed,
                    received_at=now,
                    **diag.model_dump(),
                )
            )
            acks.append(
                {
                    "seq": seq,
                    "experiment_id": experiment.id,
                    "status": experiment.status,
                    "value": experiment.value,
                }
            )
        save_belief(session, campaign.id, setup, current, step, seq)
        out = {"observations": acks, "version": bump(campaign), "step": step}
        if claim:
            claim.take(session, 200, out)
    failed = sum(c.item.failed for c in checked)
    metrics.count_observations(len(checked) - failed, failed)  # counted once committed
    return out


def _cancel_statement() -> Update:
    experiments = Experiment.__table__.c
    return (
        update(Experiment.__table__)
        .where(
            experiments.id == bindparam("experiment"),
            experiments.campaign_id == bindparam("campaign"),
            experiments.status == "pending",
        )
        .values(
            status="cancelled",
            completed_at=bindparam("cancelled_at", type_=experiments.completed_at.type),
        )
        .returning(*experiments)
    )


_CANCEL = _cancel_statement()  # built once, like db.bump_where's statements


def cancel_experiment(
    db: Database, principal: Principal, campaign_id: str, experiment_id: str
) -> dict[str, Any]:
    """Two statements when it succeeds: the campaign's bump (its lock) and the cancel."""
    project_id = scope_of(principal)
    with db.write() as session:
        bumped = bump_where(session, campaign_id, project_id=project_id) is not None
        where = {"experiment": experiment_id, "campaign": campaign_id}
        cancelled = bumped and (
            session.execute(_CANCEL, {**where, "cancelled_at": utcnow()}).one_or_none()
        )
        if not cancelled:
            _refuse_cancel(session, campaign_id, project_id, experiment_id)
        return experiment_out(cancelled)


def _refuse_cancel(
    session: Session, campaign_id: str, project_id: str | None, experiment_id: str
) -> NoReturn:
    """Why a cancel changed nothing; raising rolls back the campaign's bump."""
    campaign = writable(session, campaign_id, project_id)
    experiment = session.scalars(
        select(Experiment).where(
            Experiment.id == experiment_id, Experiment.campaign_id == campaign.id
        )
    ).one_or_none()
    if experiment is None:
        raise Problem(404, "experiment-not-found", f"no experiment {experiment_id!r}")
    raise Problem(
        409,
        "not-pending",
        f"experiment {experiment_id} is "
        f"{experiment.status}; only pending experiments can be cancelled",
        experiment=experiment_out(experiment),
    )
