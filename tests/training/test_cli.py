import argparse
import subprocess
import sys
from pathlib import Path

from training.cli import add_commands

REPO = Path(__file__).resolve().parents[2]


def test_add_commands_registers_every_hook():
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    for hook in ("cmdp-distance", "relative-depth", "movemes", "visual-actions"):
        args = parser.parse_args(["train", hook, "--export", "e", "--out", "o", "--seed", "7"])
        assert args.hook == hook and args.seed == 7 and callable(args.func)


def test_module_entry_point_runs(tmp_path):
    from training.synthetic import write_cmdp_export

    write_cmdp_export(tmp_path / "e", n_subjects=8)
    result = subprocess.run([sys.executable, "-m", "training.cli", "train", "cmdp-distance", "--export",
                             str(tmp_path / "e"), "--out", str(tmp_path / "o"), "--no-ablation", "--no-loso"],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o" / "metrics.json").exists()
    assert "holdout_reorder_position_accuracy" in result.stdout
