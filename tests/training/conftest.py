import json
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def co_lsp_subset() -> Path:
    return SHARED_DATA / "co_lsp" / "CO_LSP_train2016_subset300.json"


@pytest.fixture(scope="session")
def vvn_vocabulary() -> dict:
    return json.loads((SHARED_DATA / "vvn" / "visual_verbnet_beta2015_ids.json").read_text())


@pytest.fixture
def run_hook():
    """Run `train HOOK ...` through the CLI; returns (exit code, metrics or None)."""
    from training.cli import main

    def run(argv):
        code = main(["train", *argv, "--quiet"])
        out = Path(argv[argv.index("--out") + 1])
        path = out / "metrics.json"
        return code, (json.loads(path.read_text()) if path.exists() else None)

    return run
