"""The demo's whole loop on small sizes, then every training hook on the exports it wrote."""
from __future__ import annotations

import json

import pytest
from support import free_port

from app.cli import main


@pytest.mark.slow
def test_demo_writes_four_exports_that_the_training_hooks_read(tmp_path, capsys):
    var = tmp_path / "var"
    args = ["demo", "--port", str(free_port()), "--var", str(var), "--people", "10", "--scenes", "3",
            "--subjects", "4", "--linger", "0"]
    # The real database's exports root, ./var/exports, has something in it the demo must leave alone.
    (var / "exports" / "project-1").mkdir(parents=True)
    (var / "exports" / "project-1" / "keep.txt").write_text("another database's export")
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "crowdset demo summary" in out and out.count("done: ") == 4
    assert "/admin, log in with the token" in out  # the console is named, and how to come back to the data
    assert f"reopen this database later: crowdset serve --database-url sqlite:///{var / 'demo' / 'crowdset.db'}" in out
    exports = {p.name.split("-v")[0]: p for p in (var / "demo" / "exports").glob("project-*/*-v1")}
    assert set(exports) == {"cocoa", "lsp_relative", "co_lsp", "cmdp"}
    for fmt, directory in exports.items():
        manifest = json.loads((directory / "manifest.json").read_text())
        assert manifest["format"] == fmt and manifest["counts"]["votes"] > 0
    hooks = {"visual-actions": "cocoa", "relative-depth": "lsp_relative", "movemes": "co_lsp",
             "cmdp-distance": "cmdp"}
    for hook, fmt in hooks.items():
        extra = ["--epochs", "2"] if hook == "relative-depth" else []
        assert main(["train", hook, "--export", str(exports[fmt]), "--out", str(tmp_path / hook), *extra]) == 0
        metrics = json.loads((tmp_path / hook / "metrics.json").read_text())
        assert metrics, hook
    # A second run starts clean: the same four exports, no duplicates.
    assert main(args) == 0
    assert len(list((var / "demo" / "exports").glob("project-*/*-v*"))) == 8  # 4 directories, 4 zips
    assert (var / "exports" / "project-1" / "keep.txt").read_text() == "another database's export"
