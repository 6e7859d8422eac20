"""The machine worker (a predictor voting as one more worker) and the risk-first selection."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consolidation import OnlineBinary, OnlineMulticlass, replay
from consolidation.machine import MachineWorker, is_machine, simulated_predictions, vote_information
from consolidation.risk_first import next_task, risk_first_order
from consolidation.synthetic import make_crowd


def _crowd_with_machine(n_classes, machine_accuracy, seed=0, n_tasks=400, scores=False):
    t, w, y, truth, _ = make_crowd(n_tasks=n_tasks, n_workers=40, votes_per_task=3, n_classes=n_classes,
                                   accuracy=(0.6, 0.9), seed=seed)
    labels, score = simulated_predictions(truth, n_classes, machine_accuracy, seed=seed + 1)
    machine = MachineWorker(name="cv", score_bins=(0.9,) if scores else ())
    mt, mw, ml = machine.votes(range(n_tasks), labels.tolist(), score.tolist() if scores else None)
    return (t.tolist(), w.tolist(), y.tolist()), (mt, mw, ml), truth, labels, score, machine


@pytest.mark.parametrize("n_classes,planted", [(2, 0.85), (3, 0.75), (5, 0.6)])
def test_a_planted_quality_predictor_is_recovered_as_a_worker_with_that_quality(n_classes, planted):
    human, mach, truth, labels, _, machine = _crowd_with_machine(n_classes, planted, seed=n_classes)
    model_cls = OnlineBinary if n_classes == 2 else OnlineMulticlass
    kwargs = {} if n_classes == 2 else {"classes": list(range(n_classes))}
    model = model_cls(machine_workers=machine.workers, **kwargs).fit(
        human[0] + mach[0], human[1] + mach[1], human[2] + mach[2])
    measured = float(np.mean(labels == truth))  # this draw's accuracy, near `planted`
    assert model.worker_record("machine:cv")["accuracy"] == pytest.approx(measured, abs=0.04)


def test_score_bins_learn_how_far_each_confidence_can_be_believed():
    human, mach, truth, labels, score, machine = _crowd_with_machine(3, 0.75, seed=7, n_tasks=1500, scores=True)
    model = OnlineMulticlass(classes=[0, 1, 2], machine_workers=machine.workers).fit(
        human[0] + mach[0], human[1] + mach[1], human[2] + mach[2])
    low, high = model.worker_record("machine:cv@0")["accuracy"], model.worker_record("machine:cv@1")["accuracy"]
    # Within 0.07: a machine's record starts from knowing nothing, which pulls a small bin towards chance.
    assert low == pytest.approx(float(np.mean((labels == truth)[score < 0.9])), abs=0.07)
    assert high == pytest.approx(float(np.mean((labels == truth)[score >= 0.9])), abs=0.07)
    assert high > low + 0.1


@pytest.mark.parametrize("n_classes", [2, 4])
def test_a_random_predictor_gets_near_zero_weight_and_costs_no_accuracy(n_classes):
    human, mach, truth, _, _, machine = _crowd_with_machine(n_classes, None, seed=11 + n_classes)
    model_cls = OnlineBinary if n_classes == 2 else OnlineMulticlass
    kwargs = {} if n_classes == 2 else {"classes": list(range(n_classes))}
    alone = model_cls(**kwargs).fit(*human)
    both = model_cls(machine_workers=machine.workers, **kwargs).fit(
        human[0] + mach[0], human[1] + mach[1], human[2] + mach[2])
    prior = np.exp(both.log_prior_)
    assert vote_information(both.worker_record("machine:cv")["confusion"], prior) < 0.02
    acc_alone = np.mean(alone.labels_ == truth[alone.tasks_])
    acc_both = np.mean(both.labels_ == truth[both.tasks_])
    assert acc_both >= acc_alone - 0.01


def test_a_machine_the_model_has_not_fitted_moves_no_posterior():
    model = OnlineMulticlass(classes=[0, 1, 2], machine_workers=["machine:cv"])
    with_machine, _ = model.task_posterior(["a", "machine:cv"], [1, 2])
    alone, _ = model.task_posterior(["a"], [1])
    assert np.allclose(with_machine, alone)


def test_the_machine_does_not_shape_the_prior_a_new_person_starts_from():
    human, mach, _, _, _, machine = _crowd_with_machine(3, 0.99, seed=3)
    with_machine = OnlineMulticlass(classes=[0, 1, 2], machine_workers=machine.workers).fit(
        human[0] + mach[0], human[1] + mach[1], human[2] + mach[2])
    pooled_as_person = OnlineMulticlass(classes=[0, 1, 2]).fit(
        human[0] + mach[0], human[1] + mach[1], human[2] + mach[2])
    assert np.trace(with_machine.pooled_) < np.trace(pooled_as_person.pooled_)


def test_worker_names_and_bins():
    machine = MachineWorker(name="depth", score_bins=(0.5, 0.9))
    assert machine.worker_of() == "machine:depth"
    assert [machine.worker_of(s) for s in (0.1, 0.5, 0.89, 0.9, 1.0)] == [
        "machine:depth@0", "machine:depth@1", "machine:depth@1", "machine:depth@2", "machine:depth@2"]
    assert set(machine.workers) >= {"machine:depth", "machine:depth@0", "machine:depth@2"}
    assert is_machine("machine:depth@1") and not is_machine("prolific:machine")
    with pytest.raises(ValueError, match="finite"):
        machine.worker_of(float("nan"))


def test_vote_information_is_zero_for_noise_and_log_k_for_a_perfect_worker():
    prior = np.full(3, 1 / 3)
    assert vote_information(np.full((3, 3), 1 / 3), prior) == pytest.approx(0.0, abs=1e-12)
    assert vote_information(np.eye(3), prior) == pytest.approx(np.log(3))


def _replay_crowd(n_classes, machine_accuracy, seed):
    t, w, y, truth, _ = make_crowd(n_tasks=300, n_workers=40, votes_per_task=10, n_classes=n_classes,
                                   accuracy=(0.55, 0.95), seed=seed)
    labels, score = simulated_predictions(truth, n_classes, machine_accuracy, seed=seed + 1)
    predictions = {j: (int(labels[j]), float(score[j])) for j in range(len(truth))}
    return (t.tolist(), w.tolist(), y.tolist(), dict(enumerate(truth.tolist()))), predictions


@pytest.mark.slow
@pytest.mark.parametrize("n_classes", [2, 4])
def test_replay_a_good_machine_saves_votes_and_a_random_one_costs_no_accuracy(n_classes):
    crowd, good = _replay_crowd(n_classes, 0.9, seed=20 + n_classes)
    _, useless = _replay_crowd(n_classes, None, seed=20 + n_classes)
    alone = replay(*crowd, min_votes=1, seed=0)
    with_good = replay(*crowd, min_votes=1, seed=0, predictions=good)
    with_random = replay(*crowd, min_votes=1, seed=0, predictions=useless)
    assert with_good.mean_votes < 0.8 * alone.mean_votes
    assert with_good.online_accuracy >= alone.online_accuracy - 0.02
    assert with_random.online_accuracy >= alone.online_accuracy - 0.02
    records = with_random.machine.values()  # few votes a bin: weigh each bin's information by its votes
    assert sum(r["information"] * r["n_votes"] for r in records) / sum(r["n_votes"] for r in records) < 0.03
    assert with_good.machine and with_good.params["machine"]


@pytest.mark.slow
def test_replay_risk_first_buys_only_pool_answers_and_stops_every_task():
    crowd, good = _replay_crowd(2, 0.85, seed=5)
    result = replay(*crowd, min_votes=1, seed=1, predictions=good, policy="risk_first")
    assert (result.votes_used >= 1).all() and (result.votes_used <= result.votes_available).all()
    assert result.params["policy"] == "risk_first"
    with pytest.raises(ValueError, match="policy"):
        replay(*crowd, policy="fastest")


_arrays = st.integers(1, 30).flatmap(lambda n: st.tuples(
    st.lists(st.floats(0, 1), min_size=n, max_size=n),
    st.lists(st.integers(0, 5), min_size=n, max_size=n),
    st.lists(st.integers(0, 100), min_size=n, max_size=n),
    st.lists(st.booleans(), min_size=n, max_size=n),
))


@settings(max_examples=100, deadline=None)
@given(_arrays, st.one_of(st.none(), st.integers(1, 60)))
def test_next_task_is_the_head_of_the_risk_first_order(arrays, fairness_wait):
    risk, n_votes, waited, eligible = (np.asarray(a) for a in arrays)
    chosen = next_task(risk, n_votes, waited, eligible, fairness_wait)
    if not eligible.any():
        assert chosen is None
        return
    candidates = np.flatnonzero(eligible)
    order = risk_first_order(risk[candidates], n_votes[candidates], waited[candidates], fairness_wait)
    assert sorted(order.tolist()) == list(range(len(candidates)))
    assert chosen == candidates[order[0]]
    starved = fairness_wait is not None and (waited[candidates] >= fairness_wait).any()
    if not starved:
        assert risk[chosen] == risk[candidates].max()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0, 0.5), min_size=2, max_size=12), st.integers(1, 20))
def test_no_task_starves_under_constant_risks(risks, fairness_wait):
    """Served in a loop with fixed risks, every task is served within fairness_wait + n turns."""
    risk = np.asarray(risks)
    n = len(risk)
    last = np.zeros(n, dtype=np.int64)
    gaps = np.zeros(n, dtype=np.int64)
    for step in range(1, 8 * (fairness_wait + n)):
        j = next_task(risk, np.zeros(n), step - 1 - last, np.ones(n, dtype=bool), fairness_wait)
        gaps = np.maximum(gaps, step - last)
        gaps[j] = max(gaps[j], step - last[j])
        last[j] = step
    assert gaps.max() <= fairness_wait + n


def _write_csv(path, header, rows):
    import csv

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    return str(path)


def test_crowdset_replay_takes_a_predictions_file_and_prints_the_machine_records(tmp_path, capsys):
    from consolidation.cli import main

    t, w, y, truth, _ = make_crowd(n_tasks=200, n_workers=30, votes_per_task=8, n_classes=2, seed=4)
    labels, score = simulated_predictions(truth, 2, 0.9, seed=5)
    answers = _write_csv(tmp_path / "a.csv", ["task", "worker", "label"], zip(t, w, y))
    gold = _write_csv(tmp_path / "t.csv", ["task", "true_label"], enumerate(truth))
    preds = _write_csv(tmp_path / "p.csv", ["task", "label", "score"], zip(range(200), labels, score.round(3)))
    assert main(["replay", "--answers", answers, "--truth", gold, "--predictions", preds, "--min-votes", "1",
                 "--policy", "risk_first"]) == 0
    out = capsys.readouterr().out
    assert "order risk_first" in out and "online + machine" in out
    accuracies = [float(line.split("accuracy ")[1].split(",")[0]) for line in out.splitlines()
                  if line.strip().startswith("machine:model@")]
    assert accuracies and max(accuracies) > 0.9
    bad = _write_csv(tmp_path / "bad.csv", ["task", "label", "score"], [(0, 1, 1.7)])
    assert main(["replay", "--answers", answers, "--truth", gold, "--predictions", bad]) == 2
    assert "not between 0 and 1" in capsys.readouterr().err
