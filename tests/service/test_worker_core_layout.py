"""The worker core (app/worker_core/) stands below the services: it imports none of them but their errors,
so the services may import it without a cycle, and what they do around an answer reaches it only through
the hooks they register."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from app.worker_core import hooks

CORE = Path(__file__).resolve().parents[2] / "app" / "worker_core"


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            if node.module in ("app", "app.services"):  # `from app.services import gold` imports a module
                names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


def test_the_core_imports_no_service_but_its_errors():
    modules = sorted(CORE.glob("*.py"))
    assert len(modules) >= 10
    for path in modules:
        services = {m for m in _imported_modules(path) if m.startswith("app.services") or m == "app.jobs"}
        assert services <= {"app.services.errors"}, f"{path.name} imports {sorted(services)}"


def test_loading_the_group_commit_loads_no_service():
    code = ("import sys, app.worker_core.group_commit; "
            "print(sorted(m for m in sys.modules if m.startswith('app.services')))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                            cwd=CORE.parents[1]).stdout.strip()
    assert loaded == "['app.services', 'app.services.errors']"


def test_a_rule_nobody_registered_is_an_error_not_a_silent_skip():
    empty = hooks.AnswerHooks()
    with pytest.raises(RuntimeError, match="worker_hooks.install"):
        empty.completion_rule()
    with pytest.raises(RuntimeError, match="worker_hooks.install"):
        empty.gold_check()
    assert hooks.HOOKS.completion is not None and hooks.HOOKS.after_answer  # the suite installed them
