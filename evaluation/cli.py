"""`crowdset evaluate keypoints --gt GT.json --dt DETECTIONS.json --out DIR`."""
from __future__ import annotations

import json
import sys
from pathlib import Path


def cmd_evaluate_keypoints(args) -> int:
    from evaluation.coco_eval import EvaluationInputError
    from evaluation.report import write_report

    try:
        gt = json.loads(Path(args.gt).read_text(encoding="utf-8"))
        dts = json.loads(Path(args.dt).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        print(f"crowdset evaluate keypoints: cannot read input: {exc}", file=sys.stderr)
        return 2
    if isinstance(dts, dict) and "annotations" in dts:
        dts = dts["annotations"]
    if not isinstance(dts, list):
        print("crowdset evaluate keypoints: --dt must be a JSON list of COCO results", file=sys.stderr)
        return 2
    try:
        report = write_report(gt, dts, Path(args.out), plots=not args.no_plots, compat=args.compat)
    except (EvaluationInputError, KeyError, TypeError) as exc:
        print(f"crowdset evaluate keypoints: {exc}", file=sys.stderr)
        return 2
    m = report["metrics"]
    print(" ".join(f"{k}={v:.3f}" for k, v in m.items()))
    print(f"correction rules: {report['rules']}")
    if report["rules"] == "coco-analyze":
        table = report["analysis"]["table"]
        print(f"  {'AP':<16}" + "".join(f"{a + '@' + t:>12}" for a in table["baseline"] for t in (".5", ".75")))
        for step in report["analysis"]["steps"]:
            print(f"  {step:<16}" + "".join(f"{cells[t]['AP']:>12.3f}" for cells in table[step].values()
                                            for t in ("0.50", "0.75")))
    else:
        for step in report["diagnosis"]["correction_steps"]:
            print(f"  {step['step']:<16} AP@.5={step['AP']:.3f}")
    print(f"report: {Path(args.out) / 'report.json'}")
    return 0


def add_commands(subparsers) -> None:
    evaluate = subparsers.add_parser("evaluate", help="evaluate predictions against ground truth",
                                     epilog="example:\n"
                                            "  crowdset evaluate keypoints --gt gt.json --dt dt.json --out report")
    sub = evaluate.add_subparsers(dest="evaluate_command", required=True)
    p = sub.add_parser("keypoints", help="COCO keypoint AP/AR and pose-estimation error diagnosis",
                       epilog="example:\n  crowdset evaluate keypoints --gt gt.json --dt dt.json --out report "
                              "--compat coco-analyze")
    p.add_argument("--gt", required=True, help="COCO person_keypoints ground truth JSON")
    p.add_argument("--dt", required=True, help="COCO keypoint results JSON (a list)")
    p.add_argument("--out", required=True, help="directory for report.json and the PNG plots")
    p.add_argument("--no-plots", action="store_true", help="write report.json only")
    p.add_argument("--compat", choices=("crowdset", "coco-analyze"), default="crowdset",
                   help="correction rules: crowdset's (default: 2σ distances, best-total matching for scores, "
                        "OKS .5) or coco-analyze's code (σ distances, max OKS + soft-NMS, 10 OKS × 3 areas)")
    p.set_defaults(func=cmd_evaluate_keypoints)
