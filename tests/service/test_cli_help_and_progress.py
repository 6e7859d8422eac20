"""The CLI speaks to people: an example in every command's help, each recipe's parameters listed and
checked, and progress as whole lines when the output is not a terminal."""
from __future__ import annotations

import argparse
import io
import json

import pytest
from support import run_cli

from app import cli
from app import progress as progress_mod
from app.services import builds


def _leaf_parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
        return
    for action in subs:
        for name, child in action.choices.items():
            yield from _leaf_parsers(child, path + (name,))


def test_every_command_has_an_example_that_names_itself():
    leaves = list(_leaf_parsers(cli.build_parser()))
    assert len(leaves) >= 20  # the core commands and every domain package's
    for path, parser in leaves:
        text = parser.format_help()
        assert "example" in text, f"`crowdset {' '.join(path)} --help` has no example"
        examples = text.split("example", 1)[1].splitlines()[1:]
        shown = " ".join(path)
        assert any(f"crowdset {shown}" in line for line in examples), (path, examples)


def test_build_help_lists_every_recipes_parameters_with_defaults():
    text = next(p for path, p in _leaf_parsers(cli.build_parser("build")) if path == ("build",)).format_help()
    for recipe in builds.RECIPES.values():
        assert f"  {recipe.name}: {recipe.description}" in text
        for param in recipe.all_params:
            assert f"    {param.name}: {param.help}" in text
    assert "    pairs_per_pose: keypoint pairs asked of each pose (default 5)" in text


def test_a_parameter_of_another_recipe_is_refused_naming_what_this_one_takes(tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert run_cli("migrate", "--database-url", url, cwd=tmp_path).returncode == 0
    assert run_cli("synth", "poses", str(tmp_path / "poses"), "--n", "3", cwd=tmp_path).returncode == 0
    refused = run_cli("build", "lsp-orientation", "--source", str(tmp_path / "poses" / "keypoints.json"),
                      "--params", '{"pairs_per_pose": 3}', "--database-url", url, "--media-root",
                      str(tmp_path / "media"), cwd=tmp_path)
    assert refused.returncode == 2
    assert "unknown parameters ['pairs_per_pose'] for recipe lsp-orientation" in refused.stderr
    assert "seed" in refused.stderr and "min_area" not in refused.stderr


def test_recipes_route_lists_parameters(sqlite_service):
    recipes = {r["name"]: r for r in sqlite_service.admin.get("/api/v1/recipes").json()}
    assert set(recipes) == set(builds.RECIPES)
    depth = {p["name"]: p for p in recipes["lsp-relative"]["params"]}
    assert depth["pairs_per_pose"]["default"] == 5 and depth["min_risk"]["default"] == 0.02
    assert "k" in {p["name"] for p in recipes["coco-a"]["params"]}
    assert "k" not in depth


def test_recipe_defaults_are_the_ones_the_build_uses(tmp_path):
    """A build without params gets the listed default (pairs_per_pose 5 → 5 tasks per pose)."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert run_cli("migrate", "--database-url", url, cwd=tmp_path).returncode == 0
    assert run_cli("synth", "poses", str(tmp_path / "poses"), "--n", "4", cwd=tmp_path).returncode == 0
    built = run_cli("build", "lsp-relative", "--source", str(tmp_path / "poses" / "keypoints.json"),
                    "--database-url", url, "--media-root", str(tmp_path / "media"), cwd=tmp_path)
    assert built.returncode == 0, built.stderr
    stage = json.loads(built.stdout)["stages"][0]
    assert stage["progress"]["tasks_total"] == 4 * builds.RECIPES["lsp-relative"].param({}, "pairs_per_pose")


def test_build_and_export_show_progress_as_whole_lines_off_a_terminal(tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert run_cli("migrate", "--database-url", url, cwd=tmp_path).returncode == 0
    assert run_cli("synth", "poses", str(tmp_path / "poses"), "--n", "6", cwd=tmp_path).returncode == 0
    built = run_cli("build", "lsp-orientation", "--source", str(tmp_path / "poses" / "keypoints.json"),
                    "--database-url", url, "--media-root", str(tmp_path / "media"), cwd=tmp_path)
    assert built.returncode == 0, built.stderr
    assert "\r" not in built.stderr
    assert built.stderr.splitlines()[-1].startswith("copying images: 6/6 image (100%)")
    exported = run_cli("export", "--build", "1", "--database-url", url, "--exports-root", str(tmp_path / "exports"),
                       cwd=tmp_path)
    assert exported.returncode == 0, exported.stderr
    assert "\r" not in exported.stderr and exported.stderr.splitlines()[-1].startswith("export 1: 100/100")
    json.loads(exported.stdout)  # stdout stays the machine-readable result


@pytest.mark.parametrize("total", [None, 40])
def test_plain_lines_one_per_refresh_and_the_final_count(monkeypatch, total):
    monkeypatch.setattr(progress_mod, "PLAIN_INTERVAL_S", 0.0)  # a line at every update
    out = io.StringIO()
    bar = progress_mod.progress(desc="answers", total=total, unit="answer", file=out)
    for _ in range(40):
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and all(line.startswith("answers: ") for line in lines)
    assert lines[-1].startswith("answers: 40" + ("/40" if total else " answer"))
    assert len(lines) == 41 and len(set(lines)) == 41  # 0 to 40, never the same line twice


def test_plain_lines_are_periodic_not_per_update():
    out = io.StringIO()
    bar = progress_mod.progress(desc="copying", total=10_000, unit="image", file=out)  # 10 s between lines
    for _ in range(10_000):
        bar.update()
    bar.close()
    assert [line.split(" (")[0] for line in out.getvalue().splitlines()] == ["copying: 0/10000 image",
                                                                          "copying: 10000/10000 image"]


def test_on_a_terminal_the_bar_is_tqdms_own():
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = progress_mod.progress(desc="x", total=3, file=Terminal())
    assert not isinstance(bar, progress_mod.PlainLines)
    bar.close()
