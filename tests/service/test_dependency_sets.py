"""The locked dependency sets agree with pyproject.toml's pins, carry hashes, keep torch and the test tools
out of the service's set, and pin nothing the code never imports."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETS = {"runtime": (), "train": ("train",), "test": tuple(PYPROJECT["project"]["optional-dependencies"])}
# Runtime pins that no module imports by name: what a library loads itself.
IMPLICIT = {
    "python-multipart": "FastAPI parses form bodies with it (the console's forms)",
    "psycopg": "SQLAlchemy's postgresql+psycopg driver",
    "starlette": "pinned with FastAPI, which it is built on",
    "opentelemetry-exporter-otlp-proto-http": "the OTLP exporter the SDK loads from OTEL_* settings",
    "redis": "the storage `limits` opens for a redis:// rate_limit_storage",
}
IMPORT_NAME = {"SQLAlchemy": "sqlalchemy", "pydantic-settings": "pydantic_settings", "Jinja2": "jinja2",
               "pillow": "PIL", "prometheus-client": "prometheus_client", "opentelemetry-sdk": "opentelemetry.sdk",
               "opentelemetry-instrumentation-sqlalchemy": "opentelemetry.instrumentation.sqlalchemy"}
PACKAGES = ("app", "annotation_tasks", "consolidation", "exports", "training", "simulator", "evaluation")


def _name(requirement: str) -> str:
    return re.split(r"[\[=<>~ ]", requirement, maxsplit=1)[0]


def _normal(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _pins(requirements: list[str]) -> dict[str, str]:
    return {_normal(_name(r)): r.split("==", 1)[1] for r in requirements}


def _lock(name: str) -> dict[str, str]:
    text = (ROOT / "requirements" / f"{name}.txt").read_text()
    entries = re.findall(r"^([A-Za-z0-9_.\-]+)==(\S+)((?: \\\n\s+--hash=sha256:[0-9a-f]{64})+)", text, re.M)
    listed = re.findall(r"^[A-Za-z0-9_.\-]+==", text, re.M)
    assert len(entries) == len(listed), f"requirements/{name}.txt: a pin without a --hash"
    return {_normal(n): v for n, v, _ in entries}


@pytest.mark.parametrize("name", sorted(SETS))
def test_each_lock_holds_pyprojects_pins_with_hashes(name):
    wanted = list(PYPROJECT["project"]["dependencies"])
    for extra in SETS[name]:
        wanted += PYPROJECT["project"]["optional-dependencies"][extra]
    lock = _lock(name)
    for dist, version in _pins(wanted).items():
        assert dist in lock, f"{dist} is pinned in pyproject.toml but missing from requirements/{name}.txt"
        assert lock[dist].split("+")[0] == version, f"{dist}: pyproject {version}, requirements/{name}.txt {lock[dist]}"
    assert "setuptools" in lock  # the editable install builds without isolation


def test_the_service_set_leaves_training_and_test_tools_out():
    runtime = _lock("runtime")
    for dist in ("torch", "playwright", "pytest", "hypothesis", "ruff", "mypy", "pandas", "datasets"):
        assert dist not in runtime
    assert set(runtime) <= set(_lock("test"))
    assert all(_lock("test")[d] == v for d, v in runtime.items())  # one version of a package everywhere


def test_every_runtime_pin_is_imported_or_says_why_not():
    sources = "\n".join(p.read_text(errors="replace") for package in PACKAGES for p in (ROOT / package).rglob("*.py"))
    for requirement in PYPROJECT["project"]["dependencies"]:
        dist = _name(requirement)
        if dist in IMPLICIT:
            continue
        module = IMPORT_NAME.get(dist, dist.replace("-", "_"))
        assert re.search(rf"^\s*(?:import|from) {re.escape(module)}\b", sources, re.M), \
            f"{dist} is a runtime pin that nothing imports: drop it, or say in IMPLICIT why it is needed"
