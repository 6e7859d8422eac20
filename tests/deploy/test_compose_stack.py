"""compose.yaml's stack, built from the same files with processes (no container engine runs in CI):
PostgreSQL (scripts/with-postgres.sh), Redis (scripts/with-redis.sh), the image's command twice as the two
app replicas, the compose worker's command, and Debian's nginx on deploy/nginx.conf with only its
upstreams and port swapped for loopback ones. A small campaign goes through the proxy: a project made over
the admin API, workers leasing and answering, a consolidation and an export run by the worker, the export
downloaded."""
from __future__ import annotations

import io
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
import yaml
from conftest import _pg_admin_engine, drop_postgres_database, postgres_base_url, redis_test_url
from support import REPO, depth_payload, free_port

from app.statuses import JobStatus

pytestmark = [pytest.mark.slow, pytest.mark.postgres, pytest.mark.redis]

COMPOSE = REPO / "compose.yaml"
NGINX_CONF = REPO / "deploy" / "nginx.conf"
DOCKERFILE = REPO / "Dockerfile"
START_SECONDS = 240  # three CLI processes importing the app at once on 2 loaded cores


def dockerfile() -> tuple[dict[str, str], list[str], str]:
    """The image's ENV, its CMD and its HEALTHCHECK command."""
    text = re.sub(r"\\\n\s*", " ", DOCKERFILE.read_text())
    env: dict[str, str] = {}
    cmd: list[str] = []
    health = ""
    for line in text.splitlines():
        if line.startswith("ENV "):
            env.update(item.split("=", 1) for item in shlex.split(line[4:]))
        elif line.startswith("CMD "):
            cmd = json.loads(line[4:])
        elif line.startswith("HEALTHCHECK "):
            health = line.split(" CMD ", 1)[1]
    assert cmd and health, "the Dockerfile has a CMD and a HEALTHCHECK"
    return env, cmd, health


def loopback(command: list[str]) -> list[str]:
    """A container listens on every interface; the processes here on loopback only."""
    return [part.replace("0.0.0.0", "127.0.0.1") for part in command]


def nginx_config(port: int, upstreams: list[int], scratch: Path) -> str:
    """deploy/nginx.conf for loopback: each swap must match exactly once, so the file cannot drift from
    what this test runs."""
    text = NGINX_CONF.read_text()

    def swap(old: str, new: str) -> None:
        nonlocal text
        assert text.count(old) == 1, f"deploy/nginx.conf no longer has exactly one {old!r}"
        text = text.replace(old, new)

    swap("server app1:8000;", f"server 127.0.0.1:{upstreams[0]};")
    swap("server app2:8000;", f"server 127.0.0.1:{upstreams[1]};")
    swap("listen 8080;", f"listen 127.0.0.1:{port};")
    # Where a container's nginx keeps its files, a process here keeps them in its scratch directory.
    swap("http {", "http {\n" + "".join(f"    {name}_temp_path {scratch / name};\n"
                                        for name in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
         + f"    access_log {scratch / 'access.log'};\n")
    return text


class Stack:
    def __init__(self, scratch: Path):
        self.scratch = scratch
        self.processes: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, command: list[str], env: dict[str, str]) -> None:
        self.logs[name] = self.scratch / f"{name}.log"
        with open(self.logs[name], "wb") as log:
            self.processes[name] = subprocess.Popen(command, env=env, cwd=self.scratch, stdout=log,
                                                    stderr=subprocess.STDOUT, start_new_session=True)

    def log(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")

    def check_running(self) -> None:
        for name, process in self.processes.items():
            assert process.poll() is None, f"{name} exited with {process.returncode}:\n{self.log(name)[-3000:]}"

    def stop(self, name: str, timeout: float = 30) -> int:
        process = self.processes[name]
        if process.poll() is None:
            process.send_signal(signal.SIGQUIT if name == "nginx" else signal.SIGTERM)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(10)
        return process.returncode

    def stop_all(self) -> None:
        for name in list(self.processes):
            self.stop(name)


def wait_until(what: str, check, stack: Stack, timeout: float = START_SECONDS):
    deadline = time.monotonic() + timeout
    while True:
        stack.check_running()
        try:
            result = check()
        except httpx.TransportError:
            result = None
        if result:
            return result
        assert time.monotonic() < deadline, f"{what}: not after {timeout} s"
        time.sleep(0.25)


@pytest.fixture
def empty_postgres():
    """A database with no schema yet: the replicas migrate it as they start, one at a time."""
    base = postgres_base_url()
    name = f"stack_{uuid.uuid4().hex[:10]}"
    admin = _pg_admin_engine(base)
    with admin.connect() as conn:
        conn.exec_driver_sql(f"CREATE DATABASE {name}")
    admin.dispose()
    url = sa.engine.make_url(base).set(database=name).render_as_string(hide_password=False)
    yield url
    drop_postgres_database(url)


def stack_env(compose_env: dict, image_env: dict, database_url: str, redis_url: str, data: Path,
              bin_dir: Path) -> dict[str, str]:
    """What a replica's container sees (the image's ENV, then the compose service's), with the compose
    network's hosts and volume put where this machine has them."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CROWDSET_")}
    env.update(image_env)
    env.update({k: str(v) for k, v in compose_env.items()})
    expected = {"CROWDSET_DATABASE_URL": "postgresql+psycopg://", "CROWDSET_RATE_LIMIT_STORAGE": "redis://redis:",
                "CROWDSET_TRUSTED_PROXIES": "[", "CROWDSET_JOB_WORKER": "false"}
    for key, start in expected.items():
        assert env.get(key, "").startswith(start), f"compose.yaml's app environment: {key}={env.get(key)!r}"
    env["CROWDSET_DATABASE_URL"] = database_url
    env["CROWDSET_RATE_LIMIT_STORAGE"] = redis_url
    env["CROWDSET_TRUSTED_PROXIES"] = '["127.0.0.1"]'  # nginx, here on loopback
    for key, value in env.items():
        if value.startswith("/data/") or value.startswith("sqlite:////data/"):
            env[key] = value.replace("/data", str(data), 1)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(REPO)
    return env


def crowdset_command(bin_dir: Path) -> None:
    """`crowdset` as the image installs it: this checkout's CLI on this interpreter."""
    bin_dir.mkdir()
    script = bin_dir / "crowdset"
    script.write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -m app.cli \"$@\"\n")
    script.chmod(0o755)


def test_the_compose_stack_runs_a_campaign_through_nginx(tmp_path, empty_postgres):
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"
    if not Path(nginx).exists():
        pytest.fail("nginx is missing: `make test` installs it (scripts/ensure-packages.sh nginx:nginx)")
    redis_url = redis_test_url()
    compose = yaml.safe_load(COMPOSE.read_text())
    services = compose["services"]
    assert {"postgres", "redis", "app1", "app2", "worker", "nginx"} <= set(services)
    image_env, image_cmd, health_cmd = dockerfile()
    for name in ("app1", "app2", "worker"):
        assert services[name]["build"] == "." and services[name]["image"] == services["app1"]["image"]
    assert "command" not in services["app1"] and "command" not in services["app2"]  # the image's CMD
    assert services["nginx"]["volumes"] == ["./deploy/nginx.conf:/etc/nginx/nginx.conf:ro"]

    # Outside pytest's private tmp directory: as root, nginx's workers run as another user, who must reach
    # their temp files (request bodies past 16 KB are buffered there).
    scratch = Path(tempfile.mkdtemp(prefix="crowdset-stack-"))
    scratch.chmod(0o755)
    bin_dir = tmp_path / "bin"
    crowdset_command(bin_dir)
    data = tmp_path / "data"
    data.mkdir()
    stack = Stack(scratch)
    ports = {"app1": free_port(), "app2": free_port(), "nginx": free_port()}
    try:
        envs = {}
        for name in ("app1", "app2", "worker"):
            envs[name] = stack_env(services[name]["environment"], image_env, empty_postgres, redis_url, data,
                                   bin_dir)
        for name in ("app1", "app2"):  # started together: both run `crowdset migrate` on the empty database
            envs[name]["PORT"] = str(ports[name])
            stack.start(name, loopback(image_cmd), envs[name])
        stack.start("worker", services["worker"]["command"], envs["worker"])
        for name in ("app1", "app2"):
            base = f"http://127.0.0.1:{ports[name]}"
            wait_until(f"{name} ready", lambda b=base: httpx.get(f"{b}/healthz/ready", timeout=5).status_code == 200,
                       stack)
            # The image's HEALTHCHECK command, as Docker runs it in the container.
            subprocess.run(["sh", "-c", health_cmd], env=envs[name], check=True, timeout=60)
        wait_until("worker running", lambda: "running jobs from" in stack.log("worker"), stack)

        (scratch / "nginx.conf").write_text(nginx_config(ports["nginx"], [ports["app1"], ports["app2"]], scratch))
        stack.start("nginx", [nginx, "-p", str(scratch), "-c", str(scratch / "nginx.conf"),
                              "-e", str(scratch / "error.log"),
                              "-g", f"daemon off; pid {scratch / 'nginx.pid'};"], dict(os.environ))
        proxy = f"http://127.0.0.1:{ports['nginx']}"
        wait_until("nginx up", lambda: httpx.get(f"{proxy}/healthz/live", timeout=5).status_code == 200, stack,
                   timeout=60)

        created = subprocess.run(["crowdset", "token", "create", "--name", "stack-admin"], env=envs["app1"],
                                 capture_output=True, text=True, timeout=120)
        assert created.returncode == 0, created.stderr
        token = created.stdout.strip().splitlines()[-1]
        admin = httpx.Client(base_url=proxy, headers={"Authorization": f"Bearer {token}"}, timeout=60)
        run_campaign(admin, proxy, stack, ports, redis_url)
        admin.close()

        assert stack.stop("worker") == 0
        ran = re.findall(r"^ran job (\d+)$", stack.log("worker"), re.M)
        assert set(ran) >= set(map(str, stack.jobs)), stack.log("worker")[-3000:]
    finally:
        stack.stop_all()
        shutil.rmtree(scratch, ignore_errors=True)


def run_campaign(admin: httpx.Client, proxy: str, stack: Stack, ports: dict, redis_url: str) -> None:
    r = admin.post("/api/v1/projects", json={"name": "stack", "kind": "pairwise_depth", "redundancy": 2,
                                             "identity": "open"})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = admin.post(f"/api/v1/projects/{pid}/tasks",
                   json={"tasks": [{"external_id": f"t{i}", "payload": depth_payload(i)} for i in range(6)]})
    assert r.status_code == 201, r.text

    # A body past nginx's 16 KB in-memory buffer goes through its temp files to the app.
    bulk = admin.post("/api/v1/projects", json={"name": "bulk", "kind": "pairwise_depth"}).json()["id"]
    tasks = {"tasks": [{"external_id": f"b{i}", "payload": depth_payload(i)} for i in range(100)]}
    assert len(json.dumps(tasks)) > 16 * 1024
    r = admin.post(f"/api/v1/projects/{bulk}/tasks", json=tasks)
    assert r.status_code == 201, r.text

    # Three workers, each its own client, in turn through the proxy until nothing is left to any of them.
    workers = [httpx.Client(base_url=proxy, timeout=60) for _ in range(3)]
    leases, bearers, answered = {}, {}, [0, 0, 0]
    for w, worker in enumerate(workers):
        lease = worker.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"stack-w{w}"},
                            headers={"X-Request-ID": f"stack-w{w}-first"})
        assert lease.status_code == 201, lease.text
        assert lease.headers["x-request-id"] == f"stack-w{w}-first"  # nginx passes a caller's id on
        leases[w], bearers[w] = lease, {"Authorization": f"Bearer {lease.json()['worker_token']}"}
    while leases:
        for w in list(leases):
            got = leases[w].json()
            r = workers[w].post(f"/api/v1/assignments/{got['assignment_id']}/answer", headers=bearers[w],
                                json={"submit_token": got["submit_token"], "answer": {"closer": w % 2}})
            assert r.status_code == 200, r.text
            answered[w] += 1
            following = workers[w].post(f"/api/v1/projects/{pid}/assignments", json={}, headers=bearers[w])
            assert following.status_code in (201, 204), following.text
            if following.status_code == 201:
                leases[w] = following
            else:
                del leases[w]
    for worker in workers:
        worker.close()
    assert all(answered), answered
    answered = sum(answered)
    assert answered == 12
    assert admin.get(f"/api/v1/projects/{pid}/progress").json()["answers_submitted"] == 12

    # nginx spread the worker traffic over both replicas, and both counted it in the one Redis.
    for name in ("app1", "app2"):
        metrics = httpx.get(f"http://127.0.0.1:{ports[name]}/metrics", headers=admin.headers, timeout=30).text
        leases = sum(float(n) for n in re.findall(
            r'^crowdset_http_request_seconds_count\{[^}]*route="/api/v1/projects/\{id\}/assignments"[^}]*\} (\S+)$',
            metrics, re.M))
        assert leases > 0, f"{name} served no lease"
    import redis

    assert redis.Redis.from_url(redis_url).keys("crowdset:ip:127.0.0.1*"), "no rate-limit window in Redis"

    run = admin.post(f"/api/v1/projects/{pid}/consolidations", json={})
    assert run.status_code == 201, run.text
    run = run.json()
    wait_until("consolidation done", lambda: done(admin, run["job_id"]), stack, timeout=180)
    export = admin.post(f"/api/v1/projects/{pid}/exports", json={"consolidation_id": run["id"]})
    assert export.status_code == 201, export.text
    export = export.json()
    wait_until("export done", lambda: done(admin, export["job_id"]), stack, timeout=180)
    download = admin.get(export["file_url"])
    assert download.status_code == 200 and download.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(download.content)) as archive:
        names = archive.namelist()
        assert any(name.endswith("manifest.json") for name in names), names
    stack.jobs = [run["job_id"], export["job_id"]]  # type: ignore[attr-defined]


def done(admin: httpx.Client, job_id: int) -> dict | None:
    job = admin.get(f"/api/v1/jobs/{job_id}").json()
    assert job["status"] != JobStatus.FAILED, job
    return job if job["status"] == JobStatus.DONE else None
