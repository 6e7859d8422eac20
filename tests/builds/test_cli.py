"""The builder from the command line: build a source, answer, export."""
from __future__ import annotations

import json

from app.cli import main
from simulator.people import write_pose_set


def test_cli_build_and_export(tmp_path, sqlite_url, capsys):
    write_pose_set(tmp_path / "poses", 2, seed=1)
    media = tmp_path / "media"
    assert main(["build", "lsp-orientation", "--source", str(tmp_path / "poses" / "keypoints.json"),
                 "--database-url", sqlite_url, "--media-root", str(media), "--params", '{"votes": 1}']) == 0
    build = json.loads(capsys.readouterr().out)
    assert build["recipe"] == "lsp-orientation" and build["stages"][0]["progress"]["tasks_total"] == 2
    # Under a content-addressed folder (app/services/builds.py, _copy_media), never a build id, and under
    # names that are the bytes' digest, never the source's file names.
    stored = [p for p in media.glob("sets/*/*") if p.is_file()]
    assert len(stored) == 2 and not list(media.glob("sets/**/im0001.jpg"))
    assert {p.read_bytes() for p in stored} == {p.read_bytes() for p in (tmp_path / "poses" / "images").iterdir()}

    from app.clock import utcnow
    from app.db import make_engine, make_sessionmaker
    from app.worker_core import answering, leasing

    make_session = make_sessionmaker(make_engine(sqlite_url))
    pid = build["stages"][0]["project_id"]
    from support import open_worker_session

    with make_session() as session:
        credential = open_worker_session(session, pid, "w", utcnow())
    for _ in range(2):
        with make_session() as session:
            lease = leasing.lease_next(session, pid, credential, utcnow())
            answering.submit_answer(session, lease.assignment_id, lease.submit_token, {"angle_deg": 45.0}, None,
                                     None, utcnow(), 0.0, credential)
    assert main(["export", "--build", str(build["id"]), "--database-url", sqlite_url,
                 "--exports-root", str(tmp_path / "exports")]) == 0
    out = json.loads(capsys.readouterr().out)
    data = json.loads((tmp_path / "exports" / f"project-{pid}" / "co_lsp-v1" / "CO_LSP_train2016.json").read_text())
    assert [a["angle_avg"] for a in data["annotations"]] == [45.0, 45.0]
    assert out["manifest"]["counts"]["votes"] == 2


def test_cli_build_reports_bad_input(tmp_path, sqlite_url, capsys):
    assert main(["build", "coco-a", "--source", str(tmp_path / "missing.json"), "--database-url", sqlite_url]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["build", "coco-a", "--source", "x", "--params", "[1]", "--database-url", sqlite_url]) == 2
