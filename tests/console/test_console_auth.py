"""Console login, session cookie, CSRF and the redirect of every page to the login form."""
from __future__ import annotations

import re

import pytest
from fastapi.routing import APIRoute

from app.console_auth import SESSION_COOKIE, read_console_token


def set_cookie_headers(response) -> list[str]:
    return response.headers.get_list("set-cookie")


def session_cookie_header(response) -> str:
    (header,) = [h for h in set_cookie_headers(response) if h.startswith(f"{SESSION_COOKIE}=")]
    return header


def test_wrong_token_shows_the_error_and_sets_no_session(sqlite_service, helpers):
    res = helpers.login(sqlite_service.anon, "csa_wrong")
    assert res.status_code == 401
    assert "not a valid admin token" in res.text
    assert not any(h.startswith(f"{SESSION_COOKIE}=") for h in set_cookie_headers(res))
    assert sqlite_service.anon.get("/admin/", follow_redirects=False).status_code == 303


def test_login_sets_an_http_only_strict_cookie_and_opens_the_console(sqlite_service, helpers):
    res = helpers.login(sqlite_service.anon, sqlite_service.token)
    assert res.status_code == 303 and res.headers["location"] == "/admin/"
    header = session_cookie_header(res).lower()
    assert "httponly" in header and "samesite=strict" in header and "path=/" in header
    assert "secure" not in header.replace("samesite", "")  # tests run with secure_cookies=False
    page = sqlite_service.anon.get("/admin/")
    assert page.status_code == 200 and "Builds and projects" in page.text
    assert page.headers["cache-control"] == "no-store"


def test_cookie_is_secure_when_the_settings_say_so(sqlite_url, tmp_path, helpers):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.conftest import create_admin_token, make_settings

    settings = make_settings(sqlite_url, tmp_path)
    settings.secure_cookies = True
    app = create_app(settings)
    token = create_admin_token(app)
    with TestClient(app, base_url="https://testserver") as client:
        res = helpers.login(client, token)
        assert res.status_code == 303
        assert "; secure" in session_cookie_header(res).lower()
    app.state.engine.dispose()


def test_login_without_its_csrf_token_is_refused(sqlite_service):
    res = sqlite_service.anon.post("/admin/login", data={"token": sqlite_service.token}, follow_redirects=False)
    assert res.status_code == 403
    assert not any(h.startswith(f"{SESSION_COOKIE}=") for h in set_cookie_headers(res))


def test_login_goes_back_to_the_page_asked_for_but_never_off_site(sqlite_service, helpers):
    res = helpers.login(sqlite_service.anon, sqlite_service.token, next_path="/admin/exports")
    assert res.headers["location"] == "/admin/exports"
    sqlite_service.anon.cookies.clear()
    res = helpers.login(sqlite_service.anon, sqlite_service.token, next_path="https://evil.example/admin/")
    assert res.headers["location"] == "/admin/"


def test_post_without_or_with_a_wrong_csrf_token_is_refused(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=2)
    csrf = helpers.page_csrf(client.get(f"/admin/projects/{pid}").text)
    for data in ({"action": "pause"}, {"action": "pause", "csrf_token": "0" * 64}):
        res = client.post(f"/admin/projects/{pid}/status", data=data, follow_redirects=False)
        assert res.status_code == 403
        assert svc.admin.get(f"/api/v1/projects/{pid}").json()["status"] == "active"
    res = client.post(f"/admin/projects/{pid}/status", data={"action": "pause", "csrf_token": csrf},
                      follow_redirects=False)
    assert res.status_code == 303
    assert svc.admin.get(f"/api/v1/projects/{pid}").json()["status"] == "paused"


def test_each_login_gets_its_own_csrf_token(sqlite_service, helpers):
    client = sqlite_service.anon
    helpers.login(client, sqlite_service.token)
    first = helpers.page_csrf(client.get("/admin/").text)
    client.cookies.clear()
    helpers.login(client, sqlite_service.token)
    second = helpers.page_csrf(client.get("/admin/").text)
    assert first != second
    res = client.post("/admin/logout", data={"csrf_token": first}, follow_redirects=False)
    assert res.status_code == 403


def _console_routes(method: str) -> list[str]:
    from app.routers.console import router

    return [r.path for r in router.routes if isinstance(r, APIRoute) and method in r.methods
            and r.path != "/admin/login"]


def _fill(path: str, ids: dict[str, int]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: str(ids.get(m.group(1), "votes")), path)


def test_every_console_page_redirects_to_login_without_a_session(sqlite_service, helpers):
    svc = sqlite_service
    pid = helpers.seed_depth_project(svc, n_tasks=2)
    helpers.consolidate_now(svc, pid)
    tasks = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
    ids = {"project_id": pid, "task_id": tasks[0]["id"], "worker_id": 1, "export_id": 1, "name": 0}
    pages = _console_routes("GET")
    assert len(pages) >= 10
    for path in pages:
        url = _fill(path, ids)
        res = svc.anon.get(url, follow_redirects=False)
        assert res.status_code == 303, url
        assert res.headers["location"].startswith("/admin/login?next=")
    # A bearer token is not a console session either: pages need the cookie the login form sets.
    assert svc.admin.get("/admin/", follow_redirects=False).status_code == 303
    for path in _console_routes("POST"):
        res = svc.anon.post(_fill(path, ids), data={"action": "retire"}, follow_redirects=False)
        assert res.status_code == 303, path
    assert svc.admin.get(f"/api/v1/projects/{pid}").json()["status"] == "active"


def test_a_revoked_token_ends_its_sessions(console):
    svc, client = console
    from app.models import AdminToken
    from app.tokens import revoke_token

    with svc.app.state.sessionmaker() as session:
        name = session.query(AdminToken).one().name
        assert revoke_token(session, name, svc.clock())
    assert client.get("/admin/", follow_redirects=False).status_code == 303


def test_logout_clears_the_session(console, helpers):
    svc, client = console
    csrf = helpers.page_csrf(client.get("/admin/").text)
    res = client.post("/admin/logout", data={"csrf_token": csrf}, follow_redirects=False)
    assert res.status_code == 303
    assert 'max-age=0' in session_cookie_header(res).lower()
    client.cookies.clear()  # what the browser does with a Max-Age=0 cookie
    assert client.get("/admin/", follow_redirects=False).status_code == 303


@pytest.fixture
def wired(console):
    """The console reader wired into the API's admin check, as app/main.py should do."""
    svc, client = console
    svc.app.state.console_token_reader = read_console_token
    yield svc, client
    del svc.app.state.console_token_reader


def test_the_api_accepts_the_session_for_reads_and_csrf_checked_writes_only(wired, helpers):
    svc, client = wired
    assert client.get("/api/v1/projects").status_code == 200
    body = {"name": "from the console", "kind": "pairwise_depth"}
    assert client.post("/api/v1/projects", json=body).status_code == 401
    csrf = helpers.page_csrf(client.get("/admin/").text)
    assert client.post("/api/v1/projects", json=body, headers={"X-CSRF-Token": csrf}).status_code == 201


def test_override_is_stored_where_the_exporter_reads_it(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=2)
    run_id = helpers.consolidate_now(svc, pid)
    task_id = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][0]["id"]
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    csrf = helpers.page_csrf(client.get(url).text)
    bad = client.post(f"{url}/override", data={"csrf_token": csrf, "result": "{label: 1"}, follow_redirects=False)
    assert bad.status_code == 422
    res = client.post(f"{url}/override", data={"csrf_token": csrf, "result": '{"label": 1}', "note": "by eye"},
                      follow_redirects=False)
    assert res.status_code == 303
    record = svc.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()["results"][str(task_id)]
    assert record["override"] == {"label": 1} and record["override_note"] == "by eye"
    assert "Corrected by" in client.get(url).text
    client.post(f"{url}/override", data={"csrf_token": csrf, "action": "clear"}, follow_redirects=False)
    record = svc.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()["results"][str(task_id)]
    assert "override" not in record and "label" in record


def test_plots_are_svg_and_unknown_plots_are_404(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=2)
    res = client.get(f"/admin/projects/{pid}/plots/votes.svg")
    assert res.status_code == 200 and res.headers["content-type"].startswith("image/svg+xml")
    assert res.text.lstrip().startswith("<?xml") and "<svg" in res.text
    assert client.get(f"/admin/projects/{pid}/plots/spread.svg").status_code == 404  # not an angle project


def test_overview_shows_each_build_with_its_stages_and_their_progress(console, helpers):
    svc, client = console
    from app.models import Build
    from app.services.projects import create_project

    with svc.app.state.sessionmaker() as session:
        build = Build(recipe="lsp-relative", source="lsp_sample", params={}, status="running",
                      state={"stage_index": 0}, created_at=svc.clock())
        session.add(build)
        session.flush()
        create_project(session, name="LSP depth pairs", kind="pairwise_depth", redundancy=3, lease_seconds=900,
                       adaptive={"min_risk": 0.02, "min_votes": 2, "max_votes": 5}, instructions=None, config={},
                       now=svc.clock(), build_id=build.id, stage="depth")
        build_id = build.id
    pid = helpers.seed_depth_project(svc, n_tasks=3)
    html = client.get("/admin/").text
    section = html[html.index(f'id="build-{build_id}"'):html.index("Projects outside builds")]
    assert "lsp-relative" in section and "LSP depth pairs" in section and "1. depth" in section
    assert "adaptive: stop at risk ≤ 0.02, 2 to 5 votes" in section
    progress = svc.admin.get(f"/api/v1/projects/{pid}/progress").json()
    block = html[html.index(f'id="project-{pid}-progress"'):]
    assert f'data-figure="answers_submitted">{progress["answers_submitted"]}<' in block


@pytest.mark.parametrize("base, secure", [("https://testserver", True), ("http://testserver", False)])
def test_unset_secure_cookies_follow_the_requests_scheme(sqlite_url, tmp_path, helpers, base, secure):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.conftest import create_admin_token, make_settings

    settings = make_settings(sqlite_url, tmp_path)
    settings.secure_cookies = None
    app = create_app(settings)
    token = create_admin_token(app)
    with TestClient(app, base_url=base) as client:
        res = helpers.login(client, token)
        assert res.status_code == 303
        assert ("; secure" in session_cookie_header(res).lower()) is secure
    app.state.engine.dispose()


def test_only_a_trusted_proxy_says_the_request_was_https():
    from app.identity import came_over_https

    def scope(peer, proto, scheme="http"):
        return {"scheme": scheme, "client": (peer, 1234), "headers": [(b"x-forwarded-proto", proto.encode())]}

    proxies = ["10.0.0.0/8"]
    assert came_over_https(scope("10.1.2.3", "https"), proxies)
    assert came_over_https(scope("10.1.2.3", "http, https"), proxies)  # the nearest proxy's word counts
    assert not came_over_https(scope("10.1.2.3", "https, http"), proxies)
    assert not came_over_https(scope("203.0.113.9", "https"), proxies)  # anyone else's header is ignored
    assert not came_over_https(scope("10.1.2.3", "https"), [])
    assert came_over_https(scope("203.0.113.9", "", scheme="https"), [])
