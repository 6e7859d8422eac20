"""`crowdset demo` (what `make demo` runs): the whole loop on the embedded default, in one command.

Synthetic sources with ground truth → the four builds → served on 127.0.0.1:8000 → a simulated crowd
answers over HTTP (a person can join through the printed links) → consolidation → four exports under
./var/demo/exports, with a summary of votes and accuracy against the truth. Each run starts clean: it
owns ./var/demo (its database, media and exports) and rebuilds it, and nothing else: ./var/exports
belongs to the database of `crowdset serve`.
"""
from __future__ import annotations

import shutil
import sys
import threading
import time
from pathlib import Path

BUILDS = (
    ("coco-a", "scenes/annotations/instances.json", {"images": "scenes/images"}, {}),
    ("lsp-relative", "poses/keypoints.json", {}, {"pairs_per_pose": 3}),
    ("lsp-orientation", "poses/keypoints.json", {}, {}),
    ("cmdp-reorder", "portraits", {}, {}),
)
# Short leases so that the leases simulated workers abandon come back within the demo's minutes.
DEMO_LEASE_SECONDS = 4


def add_commands(subparsers) -> None:
    from app.cli import example

    p = subparsers.add_parser("demo", help="run the whole loop on synthetic data (what `make demo` does)",
                              epilog=example("crowdset demo --port 8080 --linger 0"))
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--var", default="var", help="working folder (default ./var)")
    p.add_argument("--workers", type=int, default=8, help="simulated annotators per build")
    p.add_argument("--people", type=int, default=16, help="synthetic people (LSP builds)")
    p.add_argument("--scenes", type=int, default=5, help="synthetic COCO-a scenes")
    p.add_argument("--subjects", type=int, default=6, help="synthetic portrait series")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--linger", type=float, default=None,
                   help="seconds to keep serving after the summary (default: until Ctrl-C on a terminal, else 0)")
    p.set_defaults(func=run_demo)


def _generate_sources(root: Path, args) -> None:
    from simulator.people import write_pose_set
    from simulator.portraits import write_portrait_series
    from simulator.scenes import write_scenes

    write_pose_set(root / "poses", args.people, seed=args.seed)
    write_scenes(root / "scenes", args.scenes, seed=args.seed)
    write_portrait_series(root / "portraits", args.subjects, seed=args.seed)


def run_demo(args) -> int:
    import httpx
    import uvicorn

    from app.main import create_app
    from app.migrate import upgrade_to_head
    from app.settings import Settings
    from app.tokens import create_token
    from simulator.cli import run_report, service_results
    from simulator.crowd import Crowd, CrowdConfig
    from simulator.report import figure_line
    from simulator.scenes import load_vvn
    from simulator.truth import TruthIndex

    started = time.monotonic()
    var = Path(args.var)
    demo = var / "demo"
    exports_root = demo / "exports"  # the demo database's own: never another database's root
    if demo.exists():
        shutil.rmtree(demo)  # a clean restart: no duplicate projects or exports
    sources = demo / "sources"
    print(f"crowdset demo: generating synthetic sources with ground truth in {sources} ...", flush=True)
    _generate_sources(sources, args)

    url = f"sqlite:///{demo / 'crowdset.db'}"
    upgrade_to_head(url)
    # The demo's projects are `open` (its simulated crowd names itself, and you can try a page with any
    # worker_id); its whole crowd is this machine, so the per-address and per-worker limits, sized for
    # people, are off, and so is the too-fast rule (simulated workers answer in milliseconds).
    settings = Settings(database_url=url, media_root=demo / "media", exports_root=exports_root, sources_root=sources,
                        secure_cookies=False, default_identity="open", rate_limit_per_minute=0,
                        address_rate_limit_per_minute=0, address_sessions_per_minute=0,
                        max_active_leases_per_address=0, min_seconds_on_task=0.0)
    app = create_app(settings)
    with app.state.sessionmaker() as session:
        token = create_token(session, "demo", app.state.clock())
    server = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port, log_level="warning",
                                           access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        if not thread.is_alive():
            print(f"crowdset demo: could not serve on {args.host}:{args.port} (is it in use?)", file=sys.stderr)
            return 1
        time.sleep(0.05)
    base = f"http://{args.host}:{args.port}"
    admin = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=60)
    builds = []
    for recipe, source, extra, params in BUILDS:
        r = admin.post("/api/v1/builds", json={"recipe": recipe, "source": source,
                                               "params": {"lease_seconds": DEMO_LEASE_SECONDS, **params}, **extra})
        if r.status_code != 201:
            print(f"crowdset demo: build {recipe} refused: {r.text}", file=sys.stderr)
            return 1
        builds.append(r.json())
    print(f"\nserving on {base}  (API docs: {base}/docs; console: {base}/admin, log in with the token)")
    print(f"admin token: {token}  (valid on the demo's database only)")
    print(f"reopen this database later: crowdset serve --database-url {url} --media-root {demo / 'media'} "
          f"--exports-root {exports_root}")
    print("annotate alongside the simulated crowd:")
    for b in builds:
        print(f"  {b['recipe']:16s} {base}/annotate/{b['stages'][0]['project_id']}?worker_id=you")

    truth = TruthIndex.from_sources(sources / "poses", sources / "scenes", sources / "portraits")
    vocabulary = load_vvn()
    total = sum(sum(s["progress"]["tasks_total"] for s in b["stages"]) for b in builds)
    from app.progress import progress

    bar = progress(desc="simulated crowd", unit="answer", file=sys.stdout)
    lock = threading.Lock()

    def tick(_):
        with lock:
            bar.update()

    summary = []
    figures = []
    runs_by_build = {}
    threads = []

    def work(index: int, build: dict) -> None:
        # Enough workers for the largest redundancy even after a few of them give a task back.
        config = CrowdConfig(n_workers=args.workers + (3 if build["recipe"] == "coco-a" else 0),
                             seed=args.seed + index, max_seconds=150, worker_prefix=f"sim{index}",
                             abandon_rate=0.02, retry_rate=0.05, idle_checks=2, idle_wait_s=0.2)
        with Crowd(base, truth, config, token=token, vocabulary=vocabulary, on_submit=tick) as crowd:
            runs_by_build[build["id"]] = crowd.run_build(build["id"], poll_s=1.5)

    for i, b in enumerate(builds):
        threads.append(threading.Thread(target=work, args=(i, b), daemon=True))
        threads[-1].start()
    for t in threads:
        t.join()
    bar.close()

    for b in builds:
        state = admin.get(f"/api/v1/builds/{b['id']}").json()
        runs = runs_by_build.get(b["id"], {})
        for pid, run in runs.items():
            try:
                results = service_results(admin, pid, _method_of(state, pid))
                figures += [{"recipe": b["recipe"], **f} for f in run_report(run, results)]
            except Exception as exc:  # a figure is nice to have; the export below is the product
                figures.append({"recipe": b["recipe"], "project_id": pid, "error": str(exc)})
        last = state["stages"][-1]["project_id"]
        r = admin.post(f"/api/v1/projects/{last}/exports", json={})
        export = r.json()
        for _ in range(600):
            export = admin.get(f"/api/v1/exports/{export['id']}").json()
            if export["status"] in ("done", "failed"):
                break
            time.sleep(0.1)
        votes = sum(s["progress"]["answers_submitted"] for s in state["stages"])
        summary.append((b["recipe"], state["status"], votes, export["status"],
                        str(exports_root / f"project-{last}" / f"{export['format']}-v{export['version']}")
                        if export["status"] == "done" else export.get("error")))

    print("\n== crowdset demo summary ==")
    print(f"{'build':16s} {'status':13s} {'votes':>6s}  export")
    for recipe, status, votes, export_status, where in summary:
        print(f"{recipe:16s} {status:13s} {votes:6d}  {export_status}: {where}")
    print("\naccuracy of the consolidated results against the synthetic truth:")
    for f in figures:
        print("  " + figure_line(f))
    print(f"\nfinished in {time.monotonic() - started:.0f} s; {total} first-stage tasks; exports in {exports_root}/")

    linger = args.linger if args.linger is not None else (float("inf") if sys.stdin.isatty() else 0.0)
    if linger > 0:
        print(f"still serving on {base} — Ctrl-C to stop", flush=True)
        try:
            deadline = time.monotonic() + linger
            while time.monotonic() < deadline and thread.is_alive():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
    server.should_exit = True
    thread.join(timeout=10)
    admin.close()
    failed = [s for s in summary if s[3] != "done"]
    return 1 if failed else 0


def _method_of(build: dict, project_id: int) -> str:
    from app.services.builds import RECIPES

    recipe = RECIPES[build["recipe"]]
    for spec, stage in zip(recipe.stages, build["stages"]):
        if stage["project_id"] == project_id:
            return spec.method
    return recipe.stages[0].method
