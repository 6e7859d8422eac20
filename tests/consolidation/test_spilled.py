"""The online model fitted on a spilled vote matrix (one block of tasks in memory at a time) is the
fit on all the votes: the service's export of a 10^7-vote LSP project must not hold its votes."""
from __future__ import annotations

import tracemalloc
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consolidation import DawidSkene, OneCoinDawidSkene, OnlineBinary, OnlineMulticlass, _vote_matrix
from consolidation._vote_matrix import SpilledTaskVoteMatrix
from consolidation.synthetic import make_crowd


def _spill(t, w, y, k, block_tasks, kernels="auto") -> SpilledTaskVoteMatrix:
    """Blocks of whole tasks in task order, worker codes as given."""
    matrix = SpilledTaskVoteMatrix(k, kernels=kernels)
    order = np.argsort(t, kind="stable")
    t, w, y = t[order], w[order], y[order]
    uniques = np.unique(t)
    for lo in range(0, len(uniques), block_tasks):
        chosen = np.isin(t, uniques[lo:lo + block_tasks])
        ids, local = np.unique(t[chosen], return_inverse=True)
        matrix.add(ids, local.astype(np.int32), w[chosen].astype(np.int32), y[chosen].astype(np.int32))
    return matrix


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 4), st.integers(1, 60), st.integers(1, 25), st.integers(0, 10**6), st.booleans())
def test_a_fit_on_spilled_blocks_equals_the_fit_on_all_votes_but_for_rounding(k, n_tasks, block_tasks, seed,
                                                                              kernels):
    t, w, y, _, _ = make_crowd(n_tasks=n_tasks, n_workers=8, votes_per_task=3, n_classes=k, seed=seed)
    binary = k == 2
    whole = (OnlineBinary() if binary else OnlineMulticlass(classes=list(range(k)))).fit(t, w, y)
    matrix = _spill(t, w, y, k, block_tasks, kernels="auto" if kernels else None)
    spilled = (OnlineBinary() if binary else OnlineMulticlass(classes=list(range(k)))).fit_blocks(matrix)
    blocks = list(spilled.posterior_blocks(matrix))
    matrix.close()
    ids = np.concatenate([b[0] for b in blocks])
    proba = np.concatenate([b[1] for b in blocks])
    n_votes = np.concatenate([b[2] for b in blocks])
    row = {v: i for i, v in enumerate(np.asarray(whole.tasks_).tolist())}
    rows = [row[v] for v in ids.tolist()]
    assert ids.tolist() == sorted(row)  # every task once, in task order
    np.testing.assert_allclose(proba, whole.proba_[rows], rtol=0, atol=1e-12)
    assert n_votes.tolist() == whole.n_votes_[rows].tolist()
    workers = {v: i for i, v in enumerate(np.asarray(whole.workers_).tolist())}
    codes = [c for c in range(matrix.n_workers) if c in workers]  # a code without a vote is at the pooled prior
    seen = [workers[c] for c in codes]
    np.testing.assert_allclose(spilled.skills_[codes], whole.skills_[seen], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.exp(spilled.log_prior_), np.exp(whole.log_prior_), rtol=0, atol=1e-12)
    if binary:
        np.testing.assert_allclose(spilled.tpr_[codes], whole.tpr_[seen], rtol=0, atol=1e-12)
        np.testing.assert_allclose(spilled.tnr_[codes], whole.tnr_[seen], rtol=0, atol=1e-12)
    # Between refits the records answer one task's posterior, with the worker codes as ids.
    p, risk = spilled.task_posterior([int(w[0])], [int(y[0])])
    q, whole_risk = whole.task_posterior([w[0]], [y[0]])
    assert np.allclose(p, q, atol=1e-12) and risk == pytest.approx(whole_risk, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from([DawidSkene, OneCoinDawidSkene]), st.integers(2, 4), st.integers(1, 60), st.integers(1, 25),
       st.integers(0, 10**6))
def test_dawid_skene_on_spilled_blocks_equals_the_fit_on_all_votes_but_for_rounding(model, k, n_tasks,
                                                                                    block_tasks, seed):
    t, w, y, _, _ = make_crowd(n_tasks=n_tasks, n_workers=8, votes_per_task=3, n_classes=k, seed=seed)
    # Both fits in float64 (the in-memory fit's EM runs in float32 by default: over 20 iterations of a
    # small, nearly flat crowd its rounding moved posteriors by up to 5e-5), so that what differs is only
    # the order of the sums; and a fixed number of iterations.
    with mock.patch.object(_vote_matrix, "_EM_DTYPE", np.float64):
        whole = model(n_iter=20, tol=0.0).fit(t, w, y)
    if len(whole.classes_) < k:  # a label nobody voted: the fit on all votes does not know it
        return
    matrix = _spill(t, w, y, k, block_tasks)
    spilled = model(n_iter=20, tol=0.0).fit_blocks(matrix)
    blocks = list(spilled.posterior_blocks(matrix))
    matrix.close()
    assert np.concatenate([b[0] for b in blocks]).tolist() == np.asarray(whole.tasks_).tolist()
    np.testing.assert_allclose(np.concatenate([b[1] for b in blocks]), whole.proba_, rtol=0, atol=1e-9)
    codes = np.asarray(whole.workers_)  # every code 0..n-1 that voted, in order
    np.testing.assert_allclose(spilled.skills_[codes], whole.skills_, rtol=0, atol=1e-9)
    np.testing.assert_allclose(spilled.priors_, whole.priors_, rtol=0, atol=1e-9)


def test_a_spilled_fit_holds_one_block_of_votes_not_all_of_them():
    """400,000 votes in blocks of 2,000 tasks (10,000 votes): the fit's own arrays are one block's and
    the worker tables; a fit on all the votes would hold ~31 B a vote (12 MB) of temporaries."""
    t, w, y, _, _ = make_crowd(n_tasks=80_000, n_workers=500, votes_per_task=5, n_classes=2, seed=3)
    matrix = _spill(t, w, y, 2, 2_000)
    del t, w, y
    model = OnlineBinary(n_iter=5)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        model.fit_blocks(matrix)
        for _ in model.posterior_blocks(matrix):
            pass
        peak = tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()
        matrix.close()
    assert peak < 3 * 2**20, f"peak {peak / 2**20:.1f} MB"


def test_an_empty_spilled_matrix_is_refused():
    matrix = SpilledTaskVoteMatrix(2)
    with pytest.raises(ValueError, match="no votes"):
        OnlineBinary().fit_blocks(matrix)
    matrix.close()
