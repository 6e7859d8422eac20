"""Consolidation benchmark: our label models against crowd-kit 1.4.2's, in the same run.

Real crowds (../shared/data/crowd), generated sparse crowds (`SPARSE`: consolidation.sparse_crowd,
heavy-tailed activity, spammers, adversaries, repeated answers; each model's defaults), and, for
`--size-methods`, synthetic crowds by size (5 votes per task, 5 classes, worker
accuracy uniform in [0.5, 0.95], tasks / 100 workers, Dawid–Skene with 20 EM iterations and no
early stop: docs/performance.md, "Consolidation"). Every (implementation, method, data set) runs in its own
subprocess, so that its peak memory (ru_maxrss, data included) is its own; the time is the fit
alone. crowd-kit runs in bench/.venv-crowdkit (see bench/requirements-crowdkit.txt); without it
the script prints our figures alone and says so.

    python bench/consolidate.py                      # real crowds + 10^5, 10^6, 10^7 votes
    python bench/consolidate.py --sizes 1e5,1e6      # fewer sizes
    python bench/consolidate.py --fits 5             # the median of 5 fits a side (default 3)
    python bench/consolidate.py --tiny               # a few seconds, a smoke test
    python bench/consolidate.py --sizes "" --fits 1 --back-memory 0
                                                     # real and sparse crowds only, every method (minutes)
    python bench/consolidate.py --sizes "" --sparse "" --methods glad,mace   # a subset

The run ends with the targets of issue 29: the default `ds` against majority vote and against
crowd-kit's best method on each crowd.
    python bench/consolidate.py --iterations 1e6:2000,1e7:2000,1e7:20000
                                                     # one EM iteration per crowd, interleaved in one process
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CROWD = ROOT / ".." / "shared" / "data" / "crowd"
CK_VENV = ROOT / "bench" / ".venv-crowdkit"
CK_PYTHON = CK_VENV / "bin" / "python"
METHODS = ("mv", "ds", "bds", "ds_ml", "ds1", "online", "wawa", "zbs", "glad", "mace", "kos")
# crowd-kit's counterpart of each of ours (ds, bds and ds_ml are all compared with its DawidSkene).
CK_METHODS = {"mv": "MajorityVote", "ds": "DawidSkene", "bds": "DawidSkene", "ds_ml": "DawidSkene",
              "ds1": "OneCoinDawidSkene", "wawa": "Wawa", "zbs": "ZeroBasedSkill", "glad": "GLAD", "mace": "MACE",
              "kos": "KOS"}
# Generated sparse crowds (consolidation.sparse_crowd): heavy-tailed activity, imbalance, spammers,
# adversaries, repeated answers; each spec is make_sparse_crowd's keywords.
SPARSE = {
    "sparse-2c": dict(n_tasks=2000, n_classes=2, seed=11),
    "sparse-3c": dict(n_tasks=2000, n_classes=3, seed=12),
    "sparse-4c-3v": dict(n_tasks=2000, n_classes=4, votes_per_task=3, seed=13),
    "sparse-3c-imb": dict(n_tasks=2000, n_classes=3, imbalance=2.0, votes_per_task=4, seed=14),
    "sparse-2c-spam": dict(n_tasks=2000, n_classes=2, votes_per_task=3, spammers=0.3, activity_tail=1.0, seed=15),
    "sparse-4c-flat": dict(n_tasks=2000, n_classes=4, votes_per_task=6, activity_tail=0.8, seed=16),
}


# ---------------------------------------------------------------------------- child side --------
def _load(spec: str):
    import numpy as np

    if spec.endswith(".npz"):
        data = np.load(spec)
        # `synthetic` (fixed EM iterations: docs/performance.md, "Consolidation") for the size crowds only.
        return data["t"], data["w"], data["y"], data["truth"], "sparse" not in data.files
    import csv

    with open(Path(spec) / "answers.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(Path(spec) / "truth.csv", newline="") as f:
        truth = {int(r["task"]): int(r["true_label"]) for r in csv.DictReader(f)}
    t = np.array([int(r["task"]) for r in rows])
    w = np.array([r["worker"] for r in rows])
    y = np.array([int(r["label"]) for r in rows])
    return t, w, y, truth, False


def _ours(method: str, synthetic: bool):
    import consolidation as cons

    fixed = dict(n_iter=20, tol=0.0) if synthetic else {}
    return {
        "mv": lambda: cons.MajorityVote(),
        "ds": lambda: cons.BayesianDawidSkene(pooling=False, **fixed),  # the default `ds` of the CLI and service
        "bds": lambda: cons.BayesianDawidSkene(**fixed),
        "ds_ml": lambda: cons.DawidSkene(**fixed),
        "ds1": lambda: cons.OneCoinDawidSkene(**fixed),
        "online": lambda: cons.OnlineMulticlass(**fixed),
        "wawa": lambda: cons.Wawa(),
        "zbs": lambda: cons.ZeroBasedSkill(),
        "glad": lambda: cons.GLAD(),
        "mace": lambda: cons.MACE(),
        "kos": lambda: cons.KOS(),
    }[method]()


def child(impl: str, method: str, spec: str) -> dict:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    t, w, y, truth, synthetic = _load(spec)
    if method == "kos" and len(np.unique(y)) != 2:
        return {"skipped": "yes/no only"}
    if impl == "ours":
        model = _ours(method, synthetic)
        start = time.perf_counter()
        model.fit(t, w, y)
        elapsed = time.perf_counter() - start
        pred_tasks, pred = np.asarray(model.tasks_), np.asarray(model.labels_)
    else:
        import warnings

        warnings.filterwarnings("ignore")
        import crowdkit.aggregation as ck
        import pandas as pd

        fixed = dict(n_iter=20, tol=0.0) if synthetic and method in ("ds", "bds", "ds_ml", "ds1") else {}
        model = getattr(ck, CK_METHODS[method])(**fixed)
        frame = pd.DataFrame({"task": t, "worker": w, "label": y})
        start = time.perf_counter()
        result = model.fit_predict(frame)
        elapsed = time.perf_counter() - start
        pred_tasks, pred = result.index.to_numpy(), result.to_numpy()
    if isinstance(truth, np.ndarray):
        accuracy = float((pred == truth[pred_tasks]).mean())
    else:
        lookup = dict(zip(pred_tasks.tolist(), pred.tolist()))
        accuracy = float(np.mean([lookup[k] == v for k, v in truth.items()]))
    return {"accuracy": accuracy, "seconds": elapsed, "peak_bytes": peak_rss_bytes()}


def peak_rss_bytes() -> int:
    """Peak resident memory of this process: VmHWM (ru_maxrss would include the parent's at fork)."""
    import resource

    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


# --------------------------------------------------------------------------- parent side --------
def back_memory(n_bytes: int) -> None:
    """Write `n_bytes` in a throw-away process, so that the next run's allocations find memory the
    host already backs. On this project's VMs (Firecracker) a guest page written for the first time
    since boot costs the host a fault: measured 0.6–4.9 ms per MB, against 0.2 ms per MB for a page
    an earlier process used and freed, which made a fresh process's MajorityVote fit at 10^7 votes up
    to 5× slower and every fit depend on what ran before (docs/performance.md, "Consolidation")."""
    if n_bytes > 0:
        subprocess.run([sys.executable, "-c", f"import numpy; numpy.ones({n_bytes // 8})"], check=True)


def run_one(python: Path | str, impl: str, method: str, spec: str, timeout: float, back: int = 0) -> dict | None:
    cmd = [str(python), str(Path(__file__).resolve()), "--child", impl, method, spec]
    back_memory(back)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "timeout": timeout}
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def crowdkit_available() -> bool:
    if not CK_PYTHON.exists():
        return False
    probe = subprocess.run([str(CK_PYTHON), "-c", "import crowdkit"], capture_output=True, timeout=120)
    return probe.returncode == 0


def setup_crowdkit() -> int:
    subprocess.run([sys.executable, "-m", "venv", str(CK_VENV)], check=True)
    return subprocess.run([str(CK_PYTHON), "-m", "pip", "install", "-r",
                           str(ROOT / "bench" / "requirements-crowdkit.txt")]).returncode


def make_synthetic(n_votes: int, directory: Path) -> str:
    """Write the crowd from a subprocess, so that this process never holds 10^7 votes."""
    path = directory / f"synthetic_{n_votes}.npz"
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--make-data", str(n_votes), str(path)],
                   check=True, cwd=ROOT)
    return str(path)


def make_sparse(name: str, directory: Path) -> str:
    path = directory / f"{name}.npz"
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--make-sparse", name, str(path)],
                   check=True, cwd=ROOT)
    return str(path)


def write_sparse(name: str, path: str) -> None:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from consolidation.sparse_crowd import make_sparse_crowd

    c = make_sparse_crowd(**SPARSE[name])
    # Sparse crowds are "real-like": fitted with each model's defaults (no fixed iterations).
    np.savez(path, t=c.tasks, w=c.workers, y=c.labels, truth=c.truth, sparse=True)


def write_synthetic(n_votes: int, path: str) -> None:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from consolidation.synthetic import make_crowd

    n_tasks = n_votes // 5
    t, w, y, truth, _ = make_crowd(
        n_tasks=n_tasks, n_workers=max(n_tasks // 100, 5), votes_per_task=5, n_classes=5,
        accuracy=(0.5, 0.95), seed=n_votes,
    )
    np.savez(path, t=t, w=w, y=y, truth=truth)


# ------------------------------------------------------------------------- one EM iteration -----
def parse_iteration_specs(text: str) -> list[tuple[int, int]]:
    """"1e6:2000,1e7:20000" → [(votes, workers), ...]."""
    specs = []
    for part in text.split(","):
        votes, _, workers = part.strip().partition(":")
        if not votes or not workers:
            raise argparse.ArgumentTypeError(f"{part!r}: expected VOTES:WORKERS, e.g. 1e6:2000")
        n_votes, n_workers = int(float(votes)), int(float(workers))
        if n_votes < 5 or n_workers < 5:
            raise argparse.ArgumentTypeError(f"{part!r}: at least 5 votes and 5 workers (5 distinct workers a task)")
        specs.append((n_votes, n_workers))
    return specs


def iteration_times(specs: list[tuple[int, int]], repeats: int) -> list[dict]:
    """Seconds of one Dawid–Skene EM iteration (E step, normalisation and the next M step's soft counts:
    `TaskVoteMatrix.posterior`) on each crowd, the crowds timed in turn `repeats` times in this process,
    so that the machine's drift hits all of them alike. Separates how the work grows with the votes
    from a single fit's one-off costs (fresh memory, id encoding), and with the workers (the per-worker
    tables outgrow the cache) from the votes."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from consolidation import DawidSkene
    from consolidation._encoding import encode_votes
    from consolidation._kernels import vote_counts
    from consolidation._vote_matrix import TaskVoteMatrix
    from consolidation.synthetic import make_crowd

    crowds = []
    for n_votes, n_workers in specs:
        t, w, y, _, _ = make_crowd(n_tasks=n_votes // 5, n_workers=n_workers, votes_per_task=5, n_classes=5,
                                   accuracy=(0.5, 0.95), seed=n_votes + n_workers)
        votes = encode_votes(t, w, y)
        del t, w, y
        matrix = TaskVoteMatrix(votes)
        proba = vote_counts(votes.t, votes.y, votes.n_tasks, 5).astype(matrix.dtype)
        proba /= proba.sum(axis=1, keepdims=True)
        soft, class_totals = matrix.soft_counts(proba), proba.sum(axis=0, dtype=np.float64)
        log_prior, log_obs = DawidSkene()._m_step(soft.reshape(votes.n_workers, 5, 5), class_totals)
        crowds.append({"votes": len(votes.t), "workers": votes.n_workers, "matrix": matrix, "proba": proba,
                       "log_obs": log_obs, "log_prior": log_prior, "seconds": []})
        del votes
    for _ in range(repeats):
        for crowd in crowds:
            start = time.perf_counter()
            crowd["matrix"].posterior(crowd["log_obs"], crowd["log_prior"], out=crowd["proba"], next_soft=True)
            crowd["seconds"].append(time.perf_counter() - start)
    return [{"votes": c["votes"], "workers": c["workers"], "min": min(c["seconds"]),
             "median": float(np.median(c["seconds"]))} for c in crowds]


def print_iterations(rows: list[dict], repeats: int) -> None:
    print(f"One EM iteration (Dawid–Skene, 5 classes, 5 votes a task), crowds timed in turn, {repeats} times each:")
    widths = (12, 8, 9, 9, 16, 12)
    print(fmt_row(("votes", "workers", "min ms", "median ms", "median ms/10^6", "vs first"), widths))
    first = rows[0]
    for row in rows:
        per_million = row["median"] * 1e3 / (row["votes"] / 1e6)
        growth = f"x{row['median'] / first['median']:.1f} for x{row['votes'] / first['votes']:g} votes"
        print(fmt_row((f"{row['votes']:,}", f"{row['workers']:,}", f"{row['min'] * 1e3:.1f}",
                       f"{row['median'] * 1e3:.1f}", f"{per_million:.1f}", growth), widths))


def fmt_row(cells, widths):
    return "  ".join(str(c).rjust(wd) if i else str(c).ljust(wd) for i, (c, wd) in enumerate(zip(cells, widths)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1e5,1e6,1e7", help="synthetic crowd sizes in votes, comma-separated")
    parser.add_argument("--tiny", action="store_true",
                        help="one real crowd and 2*10^4 synthetic votes, in-process, without crowd-kit: a few seconds")
    parser.add_argument("--no-crowdkit", action="store_true", help="our models only")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--size-methods", default="mv,ds,ds1,online",
                        help="the methods also run on the --sizes crowds "
                             "(crowd-kit's GLAD and MACE take hours at 10^7)")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per run")
    parser.add_argument("--back-memory", type=float, default=4.0, metavar="GB",
                        help="before each run, write this much memory in a throw-away process (0: don't)")
    parser.add_argument("--setup-crowdkit", action="store_true", help="create bench/.venv-crowdkit and exit")
    parser.add_argument("--iterations", type=parse_iteration_specs, metavar="VOTES:WORKERS,...",
                        help="time one EM iteration on each crowd instead (ours only, in this process)")
    parser.add_argument("--repeats", type=int, default=12, help="with --iterations: times each crowd is timed")
    parser.add_argument("--fits", type=int, default=3,
                        help="fresh-process fits of each side per method and crowd, in turn; "
                             "the table gives the median")
    parser.add_argument("--long-fit", type=float, default=60, metavar="S",
                        help="no more fits of a method and crowd once one took longer than this")
    parser.add_argument("--sparse", default=",".join(SPARSE),
                        help=f"generated sparse crowds, comma-separated (of {','.join(SPARSE)}; '' for none)")
    parser.add_argument("--make-data", nargs=2, metavar=("VOTES", "PATH"), help=argparse.SUPPRESS)
    parser.add_argument("--make-sparse", nargs=2, metavar=("NAME", "PATH"), help=argparse.SUPPRESS)
    parser.add_argument("--child", nargs=3, metavar=("IMPL", "METHOD", "DATA"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(*args.child)))
        return 0
    if args.make_data:
        write_synthetic(int(args.make_data[0]), args.make_data[1])
        return 0
    if args.make_sparse:
        write_sparse(*args.make_sparse)
        return 0
    if args.setup_crowdkit:
        return setup_crowdkit()
    if args.fits < 1:
        parser.error("--fits must be at least 1")
    if args.iterations:
        if args.repeats < 1:
            parser.error("--repeats must be at least 1")
        print_iterations(iteration_times(args.iterations, args.repeats), args.repeats)
        return 0

    methods = [m for m in args.methods.split(",") if m]
    sizes = [20_000] if args.tiny else [int(float(s)) for s in args.sizes.split(",") if s]
    use_ck = not (args.no_crowdkit or args.tiny) and crowdkit_available()
    if not use_ck:
        reason = ("--no-crowdkit or --tiny" if args.no_crowdkit or args.tiny
                  else f"not installed in {CK_VENV} (python bench/consolidate.py --setup-crowdkit)")
        print(f"crowd-kit: {reason}; printing our models alone")
    else:
        print("crowd-kit 1.4.2 from bench/.venv-crowdkit")
    if not args.tiny:
        print(f"time: the median of {args.fits} fits a side (fewer once a fit takes over {args.long_fit:g} s), "
              "each in a fresh process, the two sides in turn")
    real = ["s4_dog"] if args.tiny else ["d_sentiment", "s4_dog"]
    widths = (22, 6, 9, 9, 9, 9, 9, 9, 8)
    header = ("data (votes)", "method", "acc", "time s", "peak MB", "ck acc", "ck s", "ck MB", "speedup")
    print(fmt_row(header, widths))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        datasets = [(f"{name}", str(CROWD / name)) for name in real]
        sparse = [] if args.tiny else [n for n in args.sparse.split(",") if n]
        for name in sparse:
            if name not in SPARSE:
                parser.error(f"--sparse: unknown crowd {name!r} (choose from {','.join(SPARSE)})")
            datasets.append((name, make_sparse(name, Path(tmp))))
        for n in sizes:
            datasets.append((f"synthetic {n:.0e}".replace("e+0", "e"), make_synthetic(n, Path(tmp))))
        for label, spec in datasets:
            for method in methods:
                if label.startswith("synthetic") and method not in args.size_methods.split(","):
                    continue
                # --tiny runs in this process: its peak memory is the whole script's.
                back = int(args.back_memory * 2**30)
                runs = {"ours": [], "crowdkit": []}
                for _ in range(1 if args.tiny else args.fits):  # the two sides in turn: drift hits both alike
                    runs["ours"].append(child("ours", method, spec) if args.tiny else
                                        run_one(sys.executable, "ours", method, spec, args.timeout, back))
                    if use_ck and method != "online":
                        runs["crowdkit"].append(run_one(CK_PYTHON, "crowdkit", method, spec, args.timeout, back))
                    if any(r.get("seconds", r.get("timeout", 0)) > args.long_fit or "error" in r or "skipped" in r
                           for side in runs.values() for r in side[-1:]):
                        break  # one long fit is figure enough, and repeats of it would take the run's hours
                ours, ck = summarise(runs["ours"]), summarise(runs["crowdkit"])
                results.append({"data": label, "method": method, "ours": ours, "crowdkit": ck})
                print(fmt_row((label, method, *_cells(ours), *_cells(ck), _speedup(ours, ck)), widths), flush=True)
    print_targets(results)
    errors = [r for r in results if "error" in (r["ours"] or {})]
    for r in errors:
        print(f"error in {r['data']} {r['method']}: {r['ours']['error']}", file=sys.stderr)
    return 1 if errors else 0


def print_targets(results: list[dict]) -> None:
    """Issue 29's targets: on each crowd the default `ds` at most 0.5 point below majority vote and at
    least crowd-kit's best method there; each new model >= 20x faster than crowd-kit's, within 0.5 point."""
    def acc(res):
        return res["accuracy"] if res and "accuracy" in res else None

    by_data: dict[str, dict] = {}
    for r in results:
        by_data.setdefault(r["data"], {})[r["method"]] = r
    print("\ntargets: default ds vs majority vote and crowd-kit's best (accuracy points)")
    widths = (22, 8, 8, 8, 14, 10, 10)
    print(fmt_row(("data", "ds", "mv", "ds-mv", "ck best", "ds-ck", "ok"), widths))
    for data, methods in by_data.items():
        ds, mv = acc(methods.get("ds", {}).get("ours")), acc(methods.get("mv", {}).get("ours"))
        ck = [(acc(m["crowdkit"]), CK_METHODS[name]) for name, m in methods.items() if acc(m.get("crowdkit"))]
        if ds is None or mv is None:
            continue
        best = max(ck) if ck else None
        ok = ds >= mv - 0.005 and (best is None or ds >= best[0] - 1e-12)
        print(fmt_row((data, f"{ds:.4f}", f"{mv:.4f}", f"{100 * (ds - mv):+.2f}",
                       f"{best[0]:.4f} {best[1][:5]}" if best else "-",
                       f"{100 * (ds - best[0]):+.2f}" if best else "-", "yes" if ok else "NO"), widths))


def summarise(runs: list[dict]) -> dict | None:
    """One side's fits of one method on one crowd: the median time, the highest peak; a failed or
    timed-out fit stands for all of them. Every fit's accuracy is the same (the models are seeded)."""
    if not runs:
        return None
    for r in runs:
        if "error" in r or "skipped" in r:
            return r
    seconds = sorted(r["seconds"] for r in runs)
    return {"accuracy": runs[0]["accuracy"], "seconds": statistics.median(seconds), "all_seconds": seconds,
            "peak_bytes": max(r["peak_bytes"] for r in runs)}


def _cells(res):
    if res is None:
        return ("-", "-", "-")
    if "skipped" in res:
        return ("-", "-", "-")
    if "error" in res:
        return ("error", res["error"][:9], "-")
    return (f"{res['accuracy']:.4f}", f"{res['seconds']:.3f}", f"{res['peak_bytes'] / 2**20:.0f}")


def _speedup(ours, ck):
    if not ours or not ck or "error" in ours or "skipped" in ours or "skipped" in ck:
        return "-"
    if "timeout" in ck:  # crowd-kit ran out of time: its time is at least the limit
        return f">{ck['timeout'] / max(ours['seconds'], 1e-9):.0f}x"
    if "error" in ck:
        return "-"
    return f"{ck['seconds'] / max(ours['seconds'], 1e-9):.1f}x"


if __name__ == "__main__":
    sys.exit(main())
