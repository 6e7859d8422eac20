import json
import time
from collections import Counter, defaultdict

import pytest

from simulator import cli, report
from simulator.crowd import Crowd, CrowdConfig, stage_project_ids
from simulator.people import write_pose_set
from simulator.portraits import write_portrait_series
from simulator.truth import TruthIndex

PAIRS = [(0, 1), (2, 3), (4, 11), (6, 12), (8, 13), (1, 7)]


def _pose_tasks(root):
    doc = json.loads((root / "keypoints.json").read_text())
    tasks = []
    for r in doc["images"]:
        image = {"url": f"/media/lsp/{r['im_file']}", "width": r["width"], "height": r["height"]}
        kps = [k[:2] for k in r["keypoints"]]
        for pair in PAIRS:
            tasks.append({"kind": "pairwise_depth", "external_id": f"{r['im_file']}_{pair[0]},{pair[1]}",
                          "payload": {"image": image, "keypoints": kps, "keypoint_names": doc["joint_names"],
                                      "pair": list(pair)}})
        tasks.append({"kind": "orientation", "payload": {"image": image, "bbox": r["bbox"]}})
    return tasks


def _portrait_tasks(root):
    rows = defaultdict(list)
    for line in (root / "distances.csv").read_text().splitlines()[1:]:
        subject, pid, _, image = line.split(",")
        rows[subject].append({"portrait_id": pid, "url": f"/media/cmdp/{image}"})
    return [{"kind": "portrait_reorder", "external_id": f"cmdp-{s}",
             "payload": {"subject_id": s, "portraits": list(reversed(p))}} for s, p in rows.items()]


def test_crowd_completes_every_task_once_per_slot_despite_retries_and_abandons(tmp_path, serve, fake_service):
    write_pose_set(tmp_path / "lsp", 4, seed=1)
    write_portrait_series(tmp_path / "cmdp", 2, seed=1)
    tasks = _pose_tasks(tmp_path / "lsp") + _portrait_tasks(tmp_path / "cmdp")
    service = fake_service(tasks, redundancy=3, lease_seconds=0.3)
    url = serve(service)
    # Portrait truth registered by external id (as a build would), which the leases do not carry: the crowd
    # finds each task's id through the admin task listing. Poses are found from the payload.
    portrait_truth = TruthIndex.from_sources(tmp_path / "cmdp")
    truth = TruthIndex.from_sources(tmp_path / "lsp", by_external_id={
        t["external_id"]: portrait_truth({"kind": t["kind"], "payload": t["payload"]})
        for t in tasks if t["kind"] == "portrait_reorder"})
    # 8 workers, 10 % abandons: a task runs out of fresh workers with probability ~1e-5.
    config = CrowdConfig(n_workers=8, mix={"good": 1.0}, seed=3, retry_rate=0.3, abandon_rate=0.1,
                         max_seconds=30)
    with Crowd(url, truth, config) as crowd:  # no admin token: the external ids cannot be matched
        with pytest.raises(ValueError, match="needs an admin token"):
            crowd.run_project(1)
    assert not service.assignments
    with Crowd(url, truth, config, token=service.admin_token) as crowd:
        run = crowd.run_project(1)
    assert sorted(truth.by_task_id) == [tid for tid, t in service.tasks.items() if t["kind"] == "portrait_reorder"]

    assert run.counts["invalid_answer"] == 0 and run.counts["no_truth"] == 0, run.errors
    per_task = Counter(a["task_id"] for a in service.answers.values())
    assert per_task == {tid: 3 for tid in service.tasks}
    assert run.counts["submitted"] == len(service.answers) == 3 * len(tasks)
    assert run.counts["retried"] > 0 and service.posts >= run.counts["submitted"] + run.counts["retried"]
    assert run.counts["returned"] > 0 and run.counts["abandoned"] > 0
    assert all(len({a["worker_id"] for a in service.answers.values() if a["task_id"] == t}) == 3 for t in service.tasks)

    figures = {f["kind"]: f for f in cli.run_report(run)}
    assert figures["pairwise_depth"]["n"] == 4 * len(PAIRS)
    # The good workers answer from the truth. Which worker answers which task depends on timing, so the
    # check is on all 72 depth answers: over 40 runs 0.80 on average (s.d. 0.044, lowest 0.71); guessing
    # would reach 0.65 in 0.6 % of runs. (The merged accuracy of the 24 pairs spread 0.71-1.0.)
    depth = [s for s in run.submissions if s.kind == "pairwise_depth"]
    assert len(depth) == 3 * 4 * len(PAIRS)
    assert sum(s.answer["closer"] == s.truth["closer"] for s in depth) / len(depth) >= 0.65
    assert figures["orientation"]["mean_deg"] < 25
    assert figures["portrait_reorder"]["per_position"][0] == 1.0


def test_spammers_drag_the_merged_result_to_the_first_button(tmp_path, serve, fake_service):
    write_pose_set(tmp_path / "lsp", 3, seed=2)
    tasks = [t for t in _pose_tasks(tmp_path / "lsp") if t["kind"] == "pairwise_depth"]
    service = fake_service(tasks, redundancy=3)
    url = serve(service)
    config = CrowdConfig(n_workers=3, mix={"spammer": 1.0}, retry_rate=0, abandon_rate=0, max_seconds=20)
    with Crowd(url, TruthIndex.from_sources(tmp_path / "lsp"), config) as crowd:
        run = crowd.run_project(1)
    by_task = defaultdict(list)
    for s in run.submissions:
        by_task[s.task_id].append(s.answer)
    merged = {t: report.local_merge("pairwise_depth", a) for t, a in by_task.items()}
    assert {m["label"] for m in merged.values()} == {0}
    truth = {t: run.tasks[t]["truth"]["closer"] for t in merged}
    assert report.binary_accuracy({t: m["label"] for t, m in merged.items()}, truth) == \
        sum(v == 0 for v in truth.values()) / len(truth)


def test_an_empty_project_ends_at_once_and_limits_bound_the_run(tmp_path, serve, fake_service):
    url = serve(fake_service([], redundancy=3))
    with Crowd(url, lambda task: None, CrowdConfig(n_workers=4)) as crowd:
        start = time.monotonic()
        run = crowd.run_project(1)
    assert time.monotonic() - start < 5 and run.counts["leased"] == 0

    write_pose_set(tmp_path / "lsp", 3, seed=3)
    service = fake_service(_pose_tasks(tmp_path / "lsp"), redundancy=5)
    url = serve(service)
    with Crowd(url, TruthIndex.from_sources(tmp_path / "lsp"),
               CrowdConfig(n_workers=4, max_answers=7, abandon_rate=0)) as crowd:
        run = crowd.run_project(1)
    assert 7 <= run.counts["submitted"] <= 7 + 4


def test_idle_workers_wait_out_every_lease_the_crowd_takes(tmp_path, serve, fake_service):
    # One slot; every lease is left to expire (0.3 s). Each idle worker began its 204 streak when the
    # first lease went out, long before the later leases: had the streak not restarted at each new
    # lease, the workers left ~0.75 s in, while a lease still held the slot (CI once saw a task end a
    # vote short this way).
    write_pose_set(tmp_path / "lsp", 1, seed=5)
    task = next(t for t in _pose_tasks(tmp_path / "lsp") if t["kind"] == "orientation")
    service = fake_service([task], redundancy=1, lease_seconds=0.3)
    url = serve(service)
    config = CrowdConfig(n_workers=5, abandon_rate=1.0, abandon_return_fraction=0.0, idle_checks=3,
                         idle_wait_s=0.25, max_seconds=20)
    with Crowd(url, TruthIndex.from_sources(tmp_path / "lsp"), config) as crowd:
        run = crowd.run_project(1)
    assert run.counts["abandoned"] == 5
    assert sorted(a["worker_id"] for a in service.assignments.values()) == sorted(crowd.worker_ids)


def test_cli_simulate_reports_figures(tmp_path, serve, fake_service, capsys):
    write_pose_set(tmp_path / "lsp", 2, seed=4)
    url = serve(fake_service(_pose_tasks(tmp_path / "lsp"), redundancy=3))
    code = cli.main(["simulate", "--project", "1", "--source", str(tmp_path / "lsp"), "--url", url,
                     "--workers", "4", "--mix", "good=1", "--abandon-rate", "0", "--retry-rate", "0.2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["counts"]["1"]["submitted"] == 3 * 2 * (len(PAIRS) + 1)
    assert {f["kind"] for f in out["figures"]} == {"pairwise_depth", "orientation"}


def test_cli_refuses_a_truth_map_by_external_id_without_a_token(tmp_path, capsys):
    truth_map = tmp_path / "truth.json"
    truth_map.write_text(json.dumps({"t0": {"closer": 1}}))
    code = cli.main(["simulate", "--project", "1", "--source", str(truth_map), "--url", "http://127.0.0.1:9"])
    assert code == 2 and "needs --token" in capsys.readouterr().err


def test_stage_project_ids_reads_the_usual_shapes():
    assert stage_project_ids({"stages": [{"project_id": 3}, {"project": {"id": 4}}],
                              "project_ids": [3, 5]}) == [3, 4, 5]
