"""`crowdset train HOOK --export DIR --out DIR [--seed S] [options]`, also `python -m training.cli train ...`.

Each hook module exposes NAME, HELP, `add_arguments(parser)` and `run(args) -> metrics`; the hook
writes `metrics.json` and PNG plots into --out.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from training.readers import ExportFormatError

HOOK_MODULES = ["training.cmdp_distance", "training.relative_depth", "training.movemes",
                "training.visual_actions"]


def _hooks():
    return [importlib.import_module(name) for name in HOOK_MODULES]


def _run_hook(module):
    def func(args: argparse.Namespace) -> int:
        try:
            metrics = module.run(args)
        except (ExportFormatError, ValueError, FileNotFoundError) as exc:
            print(f"crowdset train {module.NAME}: error: {exc}", file=sys.stderr)
            return 2
        if not args.quiet:
            summary = metrics.get("summary") or {k: v for k, v in metrics.items() if isinstance(v, (int, float, str))}
            print(json.dumps(summary, indent=1, sort_keys=True, default=str))
            print(f"wrote {args.out}/metrics.json and {len(metrics.get('plots', []))} plots")
        return 0
    return func


def add_commands(subparsers) -> None:
    train = subparsers.add_parser("train", help="run a training hook on an export directory",
                                  description="Train and evaluate a model on an export; writes metrics.json "
                                              "and PNG plots to --out.",
                                  epilog="example:\n  crowdset train relative-depth "
                                         "--export var/demo/exports/project-2/lsp_relative-v1 --out var/train")
    hooks = train.add_subparsers(dest="hook", metavar="HOOK", required=True)
    for module in _hooks():
        p = hooks.add_parser(module.NAME, help=module.HELP, description=(module.__doc__ or "").strip(),
                             epilog=f"example:\n  crowdset train {module.NAME} --export {module.EXAMPLE_EXPORT} "
                                    f"--out var/train/{module.NAME}")
        p.add_argument("--export", required=True, help="export directory, zip, or dataset file")
        p.add_argument("--out", required=True, help="folder for metrics.json and plots")
        p.add_argument("--seed", type=int, default=0, help="random seed (splits, initialisation)")
        p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
        module.add_arguments(p)
        p.set_defaults(func=_run_hook(module))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.cli")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
