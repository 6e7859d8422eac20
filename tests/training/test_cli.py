import argparse
import runpy
import sys

import pytest

from training.cli import add_commands


def test_add_commands_registers_every_hook():
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    for hook in ("cmdp-distance", "relative-depth", "movemes", "visual-actions"):
        args = parser.parse_args(["train", hook, "--export", "e", "--out", "o", "--seed", "7"])
        assert args.hook == hook and args.seed == 7 and callable(args.func)


@pytest.mark.slow  # trains a model: ~2 s of CPU
# runpy warns that this file imported the module already: the `__main__` run is a fresh execution all the same.
@pytest.mark.filterwarnings("ignore:'training.cli' found in sys.modules")
def test_module_entry_point_runs(tmp_path, monkeypatch, capsys):
    """`python -m training.cli ...`, run in this process (the CLIs' one subprocess smoke test is
    tests/consolidation/test_cli.py)."""
    from training.synthetic import write_cmdp_export

    write_cmdp_export(tmp_path / "e", n_subjects=8)
    monkeypatch.setattr(sys, "argv", ["training.cli", "train", "cmdp-distance", "--export", str(tmp_path / "e"),
                                      "--out", str(tmp_path / "o"), "--no-ablation", "--no-loso"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_module("training.cli", run_name="__main__", alter_sys=True)
    assert exit_.value.code == 0
    assert (tmp_path / "o" / "metrics.json").exists()
    assert "holdout_reorder_position_accuracy" in capsys.readouterr().out
