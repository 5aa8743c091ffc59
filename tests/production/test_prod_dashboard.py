"""The dashboard (``/ui``): the same keys as the API, read-only pages, server-made SVG plots;
in process for the access rules, in headless Chromium (Debian's, driven by playwright)
against a real ``basil serve`` for what a browser sees."""

from __future__ import annotations

import os
import re
import shutil
import uuid
from pathlib import Path

import httpx
import pytest

from tests.production.conftest import sqlite_only
from tests.service.conftest import ADMIN, campaign_body, make_campaign, make_key, propose

CHROMIUM = Path(os.environ.get("BASIL_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def run_campaign(http, cid: str, results: int, pending: int) -> None:
    """``results`` measured experiments (the third one failed) and ``pending`` waiting."""
    experiments = propose(http, cid, results + pending, headers=http.headers)
    observations = [
        {"experiment_id": e["id"], "value": float((i * 7) % 5)}
        for i, e in enumerate(experiments[:results])
    ]
    observations[2] = {"experiment_id": experiments[2]["id"], "failed": True}
    response = http.post(f"/v1/campaigns/{cid}/observations", json={"observations": observations})
    assert response.status_code == 200, response.text


def test_prod_ui_needs_a_readable_key_and_never_echoes_it(client):
    reader = make_key(client, "lab", ["read"])
    writer = make_key(client, "lab", ["observe"])
    mine = make_campaign(client, project="lab")
    theirs = make_campaign(client, project="elsewhere")
    assert client.get("/ui", follow_redirects=False).headers["location"] == "/ui/login"
    wrong = {"Authorization": "Bearer basil_0000_wrong"}
    assert client.get("/ui", headers=wrong, follow_redirects=False).status_code == 303
    assert client.get("/ui", headers=writer).status_code == 403
    page = client.get("/ui", headers=reader)
    assert page.status_code == 200 and mine["id"] in page.text and theirs["id"] not in page.text
    assert client.get(f"/ui/campaigns/{theirs['id']}", headers=reader).status_code == 404
    assert "script-src" not in page.headers["content-security-policy"]  # no scripts at all
    key = reader["Authorization"].removeprefix("Bearer ")
    # The login form keeps the key in an HttpOnly cookie scoped to /ui.
    login = client.post(
        "/ui/login",
        content=f"key={key}",
        follow_redirects=False,
        headers={"Content-Type": "application/x-www-form-urlencoded"},
    )
    assert login.status_code == 303
    cookie = login.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/ui" in cookie
    detail = client.get(f"/ui/campaigns/{mine['id']}")
    assert detail.status_code == 200
    for body in (page.text, detail.text):
        assert key not in body and key.split("_", 2)[2] not in body
    assert (
        client.post(
            "/ui/login",
            content="key=nope",
            follow_redirects=False,
            headers={"Content-Type": "application/x-www-form-urlencoded"},
        ).headers["location"]
        == "/ui/login?failed=true"
    )


def test_prod_ui_campaign_page_shows_plots_and_pending(client):
    cid = make_campaign(client)["id"]
    client.headers.update(ADMIN)
    run_campaign(client, cid, results=5, pending=2)
    page = client.get(f"/ui/campaigns/{cid}").text
    for figure in ("progress", "diagnostics", "predictive"):
        assert re.search(rf'<figure class="plot" id="{figure}"><svg', page), figure
    pending = re.search(r'<table id="pending">(.*?)</table>', page, re.S).group(1)
    assert pending.count("<tr>") == 1 + 2  # header and the two pending experiments
    assert "<form" not in page and "<button" not in page and "<input" not in page


# --- in headless Chromium -------------------------------------------------------------


@pytest.fixture(scope="module")
def ui_server(live_server):
    """The session's SQLite server, with a campaign in a project of this module's own."""
    if not live_server.running:
        live_server.start()
    project = f"ui-{uuid.uuid4().hex[:8]}"
    admin = {"Authorization": f"Bearer {live_server.admin_key}"}
    with httpx.Client(base_url=live_server.base_url, headers=admin, timeout=120) as http:
        key = http.post(
            "/v1/api-keys", json={"name": "viewer", "project": project, "scopes": ["read"]}
        ).json()["key"]
        body = campaign_body(name="catalyst screen", budget=12, project=project)
        cid = http.post("/v1/campaigns", json=body).json()["id"]
        run_campaign(http, cid, results=8, pending=3)
    return live_server, key, cid


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM}: run scripts/ensure-chromium (as root)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


def watch(page) -> list[str]:
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
    return errors


@sqlite_only
def test_prod_ui_in_chromium(ui_server, browser, tmp_path):
    server, key, cid = ui_server
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = context.new_page()
    errors = watch(page)
    page.goto(f"{server.base_url}/ui")
    assert page.url.endswith("/ui/login")
    page.fill("input[name=key]", key)
    page.click("input[type=submit]")
    page.wait_for_url(f"{server.base_url}/ui")
    assert page.locator("#campaigns tbody tr").count() == 1
    page.click("text=catalyst screen")
    page.wait_for_url(f"{server.base_url}/ui/campaigns/{cid}")
    page.wait_for_load_state("networkidle")
    for figure in ("progress", "diagnostics", "predictive"):
        svg = page.locator(f"#{figure} svg")
        assert svg.count() == 1 and svg.bounding_box()["width"] > 100, figure
    assert page.locator("#pending tbody tr").count() == 3
    assert page.locator("button, form, input, select, textarea").count() == 0  # read-only
    assert key not in page.content()
    shot = tmp_path / "dashboard-campaign.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000
    if artifacts := os.environ.get("BASIL_TEST_ARTIFACTS"):
        Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(artifacts) / shot.name)
    print(f"dashboard screenshot: {shot}")
    assert errors == []
    context.close()


@sqlite_only
def test_prod_ui_in_chromium_with_a_bearer_header(ui_server, browser):
    server, key, cid = ui_server
    context = browser.new_context(extra_http_headers={"Authorization": f"Bearer {key}"})
    page = context.new_page()
    errors = watch(page)
    page.goto(f"{server.base_url}/ui/campaigns/{cid}")
    assert page.locator("svg").count() >= 3
    assert errors == []
    context.close()
