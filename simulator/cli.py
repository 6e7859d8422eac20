"""`crowdset simulate` (and `crowdset synth`): run a simulated crowd against a running service.

    crowdset simulate --project 3 --source var/synth/lsp --workers 8 --seed 1 --url http://127.0.0.1:8000
    crowdset synth poses var/synth/lsp --n 50
    python -m simulator.cli simulate ...

The lead wires `add_commands(subparsers)` into app/cli.py.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict

import httpx

from simulator import report
from simulator.crowd import API, Crowd, CrowdConfig, CrowdRun
from simulator.truth import TruthIndex
from simulator.workers import DEFAULT_MIX, parse_mix


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="answer a project or a build with a simulated crowd",
                              description="Simulated workers answer through the HTTP API; prints how close "
                                          "the merged answers came to the truth.",
                              epilog="example:\n  crowdset simulate --build 1 --source var/demo/sources/scenes "
                                     "--token \"$TOKEN\" --consolidate ds")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--project", help="project id")
    target.add_argument("--build", help="build id (its stage projects are answered as they appear)")
    p.add_argument("--source", action="append", default=[], required=True,
                   help="generated source folder (pose set, scenes, portraits) or a JSON truth map "
                        "{external_id: truth} (needs --token); repeatable")
    p.add_argument("--workers", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--url", default=os.environ.get("CROWDSET_URL", "http://127.0.0.1:8000"))
    p.add_argument("--token", default=os.environ.get("CROWDSET_TOKEN"), help="admin token (builds, consolidation)")
    p.add_argument("--mix", default=",".join(f"{k}={v}" for k, v in DEFAULT_MIX.items()),
                   help="skill mix, e.g. good=0.7,sloppy=0.15,adversarial=0.05,spammer=0.1")
    p.add_argument("--vvn", default=None, help="Visual VerbNet ids file (COCO-a actions)")
    p.add_argument("--think-ms", type=float, default=0.0, help="mean think time per answer")
    p.add_argument("--abandon-rate", type=float, default=0.03)
    p.add_argument("--retry-rate", type=float, default=0.05)
    p.add_argument("--max-seconds", type=float, default=600.0)
    p.add_argument("--max-answers", type=int, default=None)
    p.add_argument("--consolidate", metavar="METHOD", default=None,
                   help="also ask the service to consolidate with METHOD and score its results")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=simulate_command)

    g = subparsers.add_parser("synth", help="write a synthetic source dataset with ground truth",
                              epilog="example:\n  crowdset synth poses var/sources/poses --n 200 --seed 1")
    g.add_argument("what", choices=["poses", "scenes", "portraits"])
    g.add_argument("out")
    g.add_argument("--n", type=int, default=20, help="images, scenes or subjects")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--skeleton", choices=["lsp", "coco"], default="lsp")
    g.add_argument("--vvn", default=None)
    g.set_defaults(func=synth_command)


def synth_command(args) -> int:
    if args.what == "poses":
        from simulator.people import write_pose_set
        path = write_pose_set(args.out, args.n, args.seed, args.skeleton)
    elif args.what == "scenes":
        from simulator.scenes import write_scenes
        path = write_scenes(args.out, args.n, args.seed, args.vvn)
    else:
        from simulator.portraits import write_portrait_series
        path = write_portrait_series(args.out, args.n, args.seed)
    print(path)
    return 0


def run_report(run: CrowdRun, results: dict | None = None) -> list[dict]:
    """Figures per kind for one project: the service's results when given, else a local merge."""
    by_task: dict = defaultdict(list)
    for s in run.submissions:
        by_task[s.task_id].append(s.answer)
    out = []
    for kind in sorted({t["kind"] for t in run.tasks.values()}):
        tasks = {tid: t for tid, t in run.tasks.items() if t["kind"] == kind and tid in by_task}
        if not tasks:
            continue
        if results:
            merged = {tid: results[tid] for tid in tasks if tid in results}
            source = "service"
        else:
            merged = {tid: report.local_merge(kind, by_task[tid]) for tid in tasks}
            source = "local"
        if merged:
            out.append({"project_id": run.project_id, "merge": source,
                        **report.summarize(kind, merged, {tid: tasks[tid]["truth"] for tid in merged})})
    return out


def service_results(client: httpx.Client, project_id, method: str, timeout_s: float = 120.0) -> dict:
    """{task_id: result} from a consolidation run by the service."""
    r = client.post(f"{API}/projects/{project_id}/consolidations", json={"method": method})
    r.raise_for_status()
    cid = r.json()["id"]
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"{API}/projects/{project_id}/consolidations/{cid}").json()
        status = str(body.get("status", "")).lower()
        if status in {"done", "complete", "completed", "succeeded", "finished"}:
            break
        if status in {"failed", "error"} or time.monotonic() > deadline:
            raise RuntimeError(f"consolidation {cid} ended as {status!r}")
        time.sleep(0.5)
    results = body.get("results") or body.get("tasks") or []
    if isinstance(results, dict):
        return {int(k) if str(k).isdigit() else k: v for k, v in results.items()}
    return {item["task_id"]: item.get("result", item) for item in results}


def simulate_command(args) -> int:
    try:
        truth = TruthIndex.from_sources(*args.source)
        mix = parse_mix(args.mix)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if truth.by_external_id and not args.token:
        print("error: a JSON truth map {external_id: truth} needs --token (or CROWDSET_TOKEN): a lease carries no "
              "external id, so the tasks' ids come from the admin task listing", file=sys.stderr)
        return 2
    vocabulary = None
    try:
        from simulator.scenes import load_vvn
        vocabulary = load_vvn(args.vvn)
    except FileNotFoundError:
        if args.vvn:
            print(f"error: no Visual VerbNet file at {args.vvn}", file=sys.stderr)
            return 2
    config = CrowdConfig(n_workers=args.workers, mix=mix, seed=args.seed, think_time_s=args.think_ms / 1000,
                         abandon_rate=args.abandon_rate, retry_rate=args.retry_rate,
                         max_seconds=args.max_seconds, max_answers=args.max_answers)
    from app.progress import progress

    bar = progress(total=args.max_answers, unit="answer", desc="simulating", file=sys.stderr)
    crowd = Crowd(args.url, truth, config, token=args.token, vocabulary=vocabulary, on_submit=lambda s: bar.update())
    try:
        runs = crowd.run_build(args.build) if args.build else {args.project: crowd.run_project(args.project)}
        figures = []
        for pid, run in runs.items():
            results = service_results(crowd.client, pid, args.consolidate) if args.consolidate else None
            figures += run_report(run, results)
    except httpx.HTTPError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
        crowd.close()
    counts = {str(pid): dict(run.counts) for pid, run in runs.items()}
    if args.json:
        print(json.dumps({"counts": counts, "figures": figures}, indent=2, default=str))
    else:
        for pid, c in counts.items():
            print(f"project {pid}: " + ", ".join(f"{k}={v}" for k, v in sorted(c.items())))
        for f in figures:
            print(json.dumps(f, default=str))
    return 0 if all(run.counts["invalid_answer"] == 0 and run.counts["server_errors"] == 0
                    for run in runs.values()) else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="simulator")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
