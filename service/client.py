"""Python client of the Basil REST API (DESIGN.md "Public contract").

``BasilClient`` (sync) and ``AsyncBasilClient`` (async) share one request-building layer:
every endpoint is written once, in ``_Endpoints``, as a ``Call`` (method, path, query, body,
headers, whether a retry is safe); the two clients differ only in how they send a ``Call``.
Retries with exponential backoff cover connection errors and 503 (``Retry-After`` wins
when the server sends it), and only for calls that are safe to repeat: reads, cancels,
archives, and the posts that carry an ``Idempotency-Key`` (campaigns, proposals,
observations). Each logical post gets one key, generated once and reused by all of
its retries, so a retry after a lost answer gets the first answer back and writes nothing.
Creating an API key is never retried: its answer is the only copy of the key.

    with BasilClient("http://127.0.0.1:8000", api_key) as client:
        campaign = client.create_campaign(name="demo", agent="gp-ei", budget=20,
                                          design_space={"parameters": [...]},
                                          objective={"name": "yield", "goal": "maximize"})
        client.run_campaign(campaign["id"], evaluate=measure, batch_size=4, budget=20)
"""

from __future__ import annotations

import asyncio
import json
import random
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Generic, TypeVar

import httpx

Json = dict[str, Any]
R = TypeVar("R")

JOB_FINISHED = frozenset({"succeeded", "failed", "cancelled"})


class BasilError(Exception):
    """An error answer of the API, carrying its RFC 9457 problem+json."""

    def __init__(self, status: int, problem: Json, headers: Mapping[str, str] | None = None):
        self.status = status
        self.problem = problem
        self.headers = httpx.Headers(headers or {})
        self.title: str = problem.get("title") or httpx.codes.get_reason_phrase(status)
        self.detail: str = problem.get("detail") or ""
        self.field: str | None = problem.get("field")  # the request field to blame, if one
        super().__init__(f"{status} {self.title}" + (f": {self.detail}" if self.detail else ""))

    @classmethod
    def from_response(cls, response: httpx.Response) -> BasilError:
        try:
            problem = response.json()
        except ValueError:
            problem = {"detail": response.text}
        if not isinstance(problem, dict):
            problem = {"detail": problem}
        return cls(response.status_code, problem, response.headers)


class JobFailed(BasilError):
    """A job ended ``failed`` or ``cancelled``; ``job`` is its last state."""

    def __init__(self, job: Json):
        self.job = job
        error = job.get("error")
        problem = error if isinstance(error, dict) else {"detail": str(error or "")}
        status = problem.get("status") if isinstance(problem.get("status"), int) else 500
        super().__init__(status, {"title": f"job {job.get('status')}", **problem})


@dataclass(frozen=True)
class Call:
    """One API request, independent of how it is sent."""

    method: str
    path: str
    params: Mapping[str, Any] | None = None
    json: Any = None
    headers: Mapping[str, str] = field(default_factory=dict)
    retry_safe: bool = False

    def with_params(self, **params: Any) -> Call:
        return replace(self, params={**(self.params or {}), **params})


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff with full jitter; ``Retry-After`` wins when the server sends it."""

    attempts: int = 6
    base_delay: float = 0.05
    max_delay: float = 5.0

    def delay(self, attempt: int, call: Call, response: httpx.Response | None) -> float | None:
        """Seconds to wait before retry number ``attempt`` (1-based), or ``None``: give up.
        ``response`` is ``None`` when the request failed at the connection level."""
        if not call.retry_safe or attempt >= self.attempts:
            return None
        backoff = random.uniform(0, min(self.max_delay, self.base_delay * 2 ** (attempt - 1)))
        if response is None:
            return backoff
        if response.status_code == 503:
            retry_after = _retry_after(response)
            return backoff if retry_after is None else retry_after
        return None


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("Retry-After")
    try:
        return None if value is None else min(max(float(value), 0.0), 60.0)
    except ValueError:  # an HTTP date: not worth parsing for a loopback-scale wait
        return 1.0


def _result(response: httpx.Response) -> Any:
    if response.is_error:
        raise BasilError.from_response(response)
    if response.status_code == 204 or not response.content:
        return None
    return response.json()


def _keyed_post(path: str, body: Json, idempotency_key: str | None) -> Call:
    """A post the server runs at most once per key: one key per logical call (generated
    unless given), so every retry of it is safe."""
    return Call("POST", path, json=body,
                headers={"Idempotency-Key": idempotency_key or uuid.uuid4().hex},
                retry_safe=True)


def _drop_none(**fields: Any) -> Json:
    return {k: v for k, v in fields.items() if v is not None}


def _next_page(call: Call, page: Json) -> Call | None:
    cursor = page.get("next_cursor")
    return None if cursor is None else call.with_params(cursor=cursor)


def _finished_job(job: Json) -> Json | None:
    """The job if it is over (raises if it did not succeed), else ``None``."""
    if job["status"] not in JOB_FINISHED:
        return None
    if job["status"] != "succeeded":
        raise JobFailed(job)
    return job


class _Endpoints(Generic[R]):
    """Every endpoint, written once. ``R`` is ``Json`` for the sync client and
    ``Awaitable[Json]`` for the async one; ``_send`` is what differs."""

    def _send(self, call: Call) -> R:
        raise NotImplementedError

    # --- agents and keys ---
    def agents(self) -> R:
        return self._send(Call("GET", "/v1/agents", retry_safe=True))

    def create_api_key(self, name: str, project: str, scopes: Sequence[str]) -> R:
        """Admin only; the answer holds the ``key``, shown this once."""
        body = {"name": name, "project": project, "scopes": list(scopes)}
        return self._send(Call("POST", "/v1/api-keys", json=body))

    # --- campaigns ---
    def create_campaign(
        self,
        *,
        name: str,
        agent: str,
        design_space: Json,
        objective: Json,
        budget: int,
        reward: str | None = None,
        planner: Json | None = None,
        seed: int | None = None,
        project: str | None = None,
        idempotency_key: str | None = None,
    ) -> R:
        body = _drop_none(name=name, agent=agent, design_space=design_space, objective=objective,
                          budget=budget, reward=reward, planner=planner, seed=seed,
                          project=project)
        return self._send(_keyed_post("/v1/campaigns", body, idempotency_key))

    def _campaigns_call(self, limit: int | None, cursor: str | None) -> Call:
        return Call("GET", "/v1/campaigns", params=_drop_none(limit=limit, cursor=cursor),
                    retry_safe=True)

    def list_campaigns(self, limit: int | None = None, cursor: str | None = None) -> R:
        """One page: ``{"campaigns": [...], "next_cursor": ...}``."""
        return self._send(self._campaigns_call(limit, cursor))

    def get_campaign(self, campaign_id: str) -> R:
        return self._send(Call("GET", f"/v1/campaigns/{campaign_id}", retry_safe=True))

    def archive_campaign(self, campaign_id: str) -> R:
        return self._send(Call("DELETE", f"/v1/campaigns/{campaign_id}", retry_safe=True))

    # --- proposals and jobs ---
    def _proposal_call(
        self, campaign_id: str, count: int, particles: int | None, depth: int | None,
        run_async: bool, idempotency_key: str | None,
    ) -> Call:
        body = _drop_none(count=count, particles=particles, depth=depth)
        if run_async:
            body["async"] = True
        return _keyed_post(f"/v1/campaigns/{campaign_id}/proposals", body, idempotency_key)

    def propose(
        self, campaign_id: str, count: int = 1, *, particles: int | None = None,
        depth: int | None = None, idempotency_key: str | None = None,
    ) -> R:
        """``{"experiments": [{id, parameters, status}, ...], "version"}``. A retried
        request hands back the same experiments, never a second batch."""
        return self._send(self._proposal_call(campaign_id, count, particles, depth, False,
                                              idempotency_key))

    def submit_proposal_job(
        self, campaign_id: str, count: int = 1, *, particles: int | None = None,
        depth: int | None = None, idempotency_key: str | None = None,
    ) -> R:
        """``async: true``: answers 202 with the job; see ``propose_and_wait``."""
        return self._send(self._proposal_call(campaign_id, count, particles, depth, True,
                                              idempotency_key))

    def get_job(self, job_id: str) -> R:
        return self._send(Call("GET", f"/v1/jobs/{job_id}", retry_safe=True))

    def cancel_job(self, job_id: str) -> R:
        return self._send(Call("POST", f"/v1/jobs/{job_id}/cancel", retry_safe=True))

    # --- observations and experiments ---
    def observe(
        self, campaign_id: str, observations: Sequence[Json], *, idempotency_key: str | None = None
    ) -> R:
        """Post results: each ``{experiment_id, value}`` or ``{parameters, value}``. One
        ``Idempotency-Key`` per call (generated unless given), reused by every retry."""
        return self._send(_keyed_post(f"/v1/campaigns/{campaign_id}/observations",
                                      {"observations": list(observations)}, idempotency_key))

    def tell(
        self, campaign_id: str, experiment_id: str, value: float | None, *,
        idempotency_key: str | None = None,
    ) -> R:
        """One result of one proposed experiment; ``value=None``: the experiment failed."""
        outcome = {"failed": True} if value is None else {"value": value}
        return self.observe(campaign_id, [{"experiment_id": experiment_id, **outcome}],
                            idempotency_key=idempotency_key)

    def _experiments_call(
        self, campaign_id: str, status: str | None, limit: int | None, cursor: str | None
    ) -> Call:
        params = _drop_none(status=status, limit=limit, cursor=cursor)
        return Call("GET", f"/v1/campaigns/{campaign_id}/experiments", params=params,
                    retry_safe=True)

    def list_experiments(
        self, campaign_id: str, status: str | None = None, limit: int | None = None,
        cursor: str | None = None,
    ) -> R:
        return self._send(self._experiments_call(campaign_id, status, limit, cursor))

    def cancel_experiment(self, campaign_id: str, experiment_id: str) -> R:
        path = f"/v1/campaigns/{campaign_id}/experiments/{experiment_id}/cancel"
        return self._send(Call("POST", path, retry_safe=True))

    # --- belief and history ---
    def belief(self, campaign_id: str, at: Sequence[Json] | None = None) -> R:
        """Belief diagnostics; ``at``: parameter dicts to get the predictive at."""
        params = None if at is None else {"at": json.dumps(list(at), separators=(",", ":"))}
        return self._send(Call("GET", f"/v1/campaigns/{campaign_id}/belief", params=params,
                               retry_safe=True))

    def _history_call(self, campaign_id: str, limit: int | None, cursor: str | None) -> Call:
        return Call("GET", f"/v1/campaigns/{campaign_id}/history",
                    params=_drop_none(limit=limit, cursor=cursor), retry_safe=True)

    def history(
        self, campaign_id: str, limit: int | None = None, cursor: str | None = None
    ) -> R:
        return self._send(self._history_call(campaign_id, limit, cursor))


def _auth_headers(api_key: str | None) -> dict[str, str]:
    return {} if api_key is None else {"Authorization": f"Bearer {api_key}"}


class BasilClient(_Endpoints[Json]):
    """Synchronous client. ``transport`` lets tests and embedders pass any httpx transport."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        retry: RetryPolicy = RetryPolicy(),
        transport: httpx.BaseTransport | None = None,
    ):
        self.retry = retry
        self._http = httpx.Client(base_url=base_url, headers=_auth_headers(api_key),
                                  timeout=timeout, transport=transport)

    def __enter__(self) -> BasilClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: Call) -> Json:
        attempt = 0
        while True:
            attempt += 1
            try:
                response = self._http.request(call.method, call.path, params=call.params,
                                              json=call.json, headers=call.headers)
            except httpx.TransportError:
                wait = self.retry.delay(attempt, call, None)
                if wait is None:
                    raise
            else:
                wait = self.retry.delay(attempt, call, response)
                if wait is None:
                    return _result(response)
            time.sleep(wait)

    def _pages(self, call: Call, key: str) -> Iterator[Json]:
        next_call: Call | None = call
        while next_call is not None:
            page = self._send(next_call)
            yield from page[key]
            next_call = _next_page(next_call, page)

    def iter_campaigns(self, page_size: int | None = None) -> Iterator[Json]:
        return self._pages(self._campaigns_call(page_size, None), "campaigns")

    def iter_experiments(
        self, campaign_id: str, status: str | None = None, page_size: int | None = None
    ) -> Iterator[Json]:
        return self._pages(self._experiments_call(campaign_id, status, page_size, None),
                           "experiments")

    def iter_history(self, campaign_id: str, page_size: int | None = None) -> Iterator[Json]:
        return self._pages(self._history_call(campaign_id, page_size, None), "observations")

    def wait_job(self, job_id: str, *, timeout: float = 300.0, interval: float = 0.05) -> Json:
        """Poll until the job is over; its final state, or ``JobFailed``/``TimeoutError``."""
        deadline = time.monotonic() + timeout
        while (job := _finished_job(self.get_job(job_id))) is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} not finished after {timeout} s")
            time.sleep(interval)
            interval = min(interval * 1.5, 1.0)
        return job

    def propose_and_wait(self, campaign_id: str, count: int = 1, **budget: Any) -> Json:
        """An ``async`` proposal, polled to its end; the job's ``result``."""
        job = self.submit_proposal_job(campaign_id, count, **budget)
        return self.wait_job(job["id"])["result"]

    def ask_tell(self, campaign_id: str) -> AskTell:
        return AskTell(self, campaign_id)

    def run_campaign(
        self,
        campaign_id: str,
        evaluate: Callable[[Json], float | None],
        *,
        batch_size: int = 4,
        budget: int,
        **planning: Any,
    ) -> list[Json]:
        """Ask ``batch_size`` experiments at a time, ``evaluate`` each one's parameters
        (``None``: the experiment failed) and tell the result, until ``budget`` experiments
        were run. Returns ``{experiment, value}`` per experiment, in the order run."""
        loop = self.ask_tell(campaign_id)
        results: list[Json] = []
        while len(results) < budget:
            for experiment in loop.ask(min(batch_size, budget - len(results)), **planning):
                value = evaluate(experiment["parameters"])
                loop.tell(experiment["id"], value)
                results.append({"experiment": experiment, "value": value})
        return results


class AskTell:
    """The ask/tell loop of one campaign: ``ask(n)`` hands out experiments, ``tell(id, value)``
    reports one back (``value=None``: the experiment failed)."""

    def __init__(self, client: BasilClient, campaign_id: str):
        self.client = client
        self.campaign_id = campaign_id
        self.pending: dict[str, Json] = {}

    def ask(self, n: int = 1, **planning: Any) -> list[Json]:
        experiments = self.client.propose(self.campaign_id, n, **planning)["experiments"]
        self.pending.update({e["id"]: e for e in experiments})
        return experiments

    def tell(
        self, experiment_id: str, value: float | None, *, idempotency_key: str | None = None
    ) -> Json:
        answer = self.client.tell(self.campaign_id, experiment_id, value,
                                  idempotency_key=idempotency_key)
        self.pending.pop(experiment_id, None)
        return answer


class AsyncBasilClient(_Endpoints[Awaitable[Json]]):
    """Asynchronous client: the same endpoints, each returning an awaitable."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        retry: RetryPolicy = RetryPolicy(),
        transport: httpx.AsyncBaseTransport | None = None,
    ):
        self.retry = retry
        self._http = httpx.AsyncClient(base_url=base_url, headers=_auth_headers(api_key),
                                       timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncBasilClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, call: Call) -> Json:
        attempt = 0
        while True:
            attempt += 1
            try:
                response = await self._http.request(call.method, call.path, params=call.params,
                                                    json=call.json, headers=call.headers)
            except httpx.TransportError:
                wait = self.retry.delay(attempt, call, None)
                if wait is None:
                    raise
            else:
                wait = self.retry.delay(attempt, call, response)
                if wait is None:
                    return _result(response)
            await asyncio.sleep(wait)

    async def _pages(self, call: Call, key: str) -> AsyncIterator[Json]:
        next_call: Call | None = call
        while next_call is not None:
            page = await self._send(next_call)
            for item in page[key]:
                yield item
            next_call = _next_page(next_call, page)

    def iter_campaigns(self, page_size: int | None = None) -> AsyncIterator[Json]:
        return self._pages(self._campaigns_call(page_size, None), "campaigns")

    def iter_experiments(
        self, campaign_id: str, status: str | None = None, page_size: int | None = None
    ) -> AsyncIterator[Json]:
        return self._pages(self._experiments_call(campaign_id, status, page_size, None),
                           "experiments")

    def iter_history(self, campaign_id: str, page_size: int | None = None) -> AsyncIterator[Json]:
        return self._pages(self._history_call(campaign_id, page_size, None), "observations")

    async def wait_job(
        self, job_id: str, *, timeout: float = 300.0, interval: float = 0.05
    ) -> Json:
        deadline = time.monotonic() + timeout
        while (job := _finished_job(await self.get_job(job_id))) is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} not finished after {timeout} s")
            await asyncio.sleep(interval)
            interval = min(interval * 1.5, 1.0)
        return job

    async def propose_and_wait(self, campaign_id: str, count: int = 1, **budget: Any) -> Json:
        job = await self.submit_proposal_job(campaign_id, count, **budget)
        return (await self.wait_job(job["id"]))["result"]
