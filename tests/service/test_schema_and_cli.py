"""The app refuses an old schema; the CLI migrates and manages tokens."""
from __future__ import annotations

import pytest
from support import run_cli

from app import cli
from app.main import create_app
from app.migrate import SchemaNotAtHead
from app.settings import Settings


def test_app_refuses_database_not_at_head(tmp_path):
    with pytest.raises(SchemaNotAtHead, match="crowdset migrate"):
        create_app(Settings(database_url=f"sqlite:///{tmp_path / 'empty.db'}"))


def test_cli_migrate_token_create_and_revoke(tmp_path, database_url):
    refused = run_cli("token", "create", "--database-url", f"sqlite:///{tmp_path / 'new.db'}", cwd=tmp_path)
    assert refused.returncode == 2 and "crowdset migrate" in refused.stderr
    assert run_cli("migrate", "--database-url", database_url, cwd=tmp_path).returncode == 0
    created = run_cli("token", "create", "--name", "ops", "--database-url", database_url, cwd=tmp_path)
    assert created.returncode == 0, created.stderr
    token = created.stdout.strip().splitlines()[-1]
    app = create_app(Settings(database_url=database_url))
    from fastapi.testclient import TestClient

    with TestClient(app) as client:
        assert client.get("/api/v1/projects", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        again = run_cli("token", "create", "--name", "ops", "--database-url", database_url, cwd=tmp_path)
        assert again.returncode == 2 and "exists" in again.stderr
        assert run_cli("token", "revoke", "ops", "--database-url", database_url, cwd=tmp_path).returncode == 0
        assert client.get("/api/v1/projects", headers={"Authorization": f"Bearer {token}"}).status_code == 401
    app.state.engine.dispose()
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    with engine.connect() as conn:
        hashes = [row[0] for row in conn.execute(text("SELECT token_hash FROM admin_tokens"))]
    engine.dispose()
    assert token not in hashes and all(len(h) == 64 for h in hashes)  # stored hashed, never in clear


def test_cli_version_and_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as shown:
        cli.main(["--version"])
    assert shown.value.code == 0 and capsys.readouterr().out.startswith("crowdset ")
    # an unreachable database: one line with the database's reason, no traceback
    down = run_cli("export", "--project", "1", "--database-url", "postgresql+psycopg://u:secret@127.0.0.1:1/x",
                   cwd=tmp_path)
    assert down.returncode == 1 and len(down.stderr.strip().splitlines()) == 1
    assert "cannot use the database" in down.stderr and "Traceback" not in down.stderr and "secret" not in down.stderr
    # a refused request: its field and reason, never the raw JSON of the error
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert run_cli("migrate", "--database-url", url, cwd=tmp_path).returncode == 0
    (tmp_path / "src.json").write_text('{"images": [], "annotations": [], "categories": []}')
    bad = run_cli("build", "coco-a", "--source", str(tmp_path / "src.json"), "--params", '{"nope": 1}',
                  "--database-url", url, cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.startswith("crowdset: params: unknown parameters ['nope']")
    assert '"loc"' not in bad.stderr
    with pytest.raises(Exception, match="Connection refused|connection"):  # --debug: the error itself
        cli.main(["--debug", "export", "--project", "1", "--database-url", "postgresql+psycopg://u@127.0.0.1:1/x"])


def test_describe_error_names_each_field_of_a_refusal():
    from app.services.errors import Invalid

    text = cli.describe_error(Invalid([{"loc": ["body", "params", "k"], "msg": "must be >= 1"},
                                       {"loc": ["body", "format"], "msg": "unknown format 'x'"}]))
    assert text == "params.k: must be >= 1; format: unknown format 'x'"
    assert len(cli.describe_error(ValueError("x" * 10_000))) <= 500
