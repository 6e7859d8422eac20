"""The fast EM path (blocked, fused, float32, scipy's C kernels) against its plain fallback."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import consolidation._vote_matrix as vote_matrix_module
from consolidation import DawidSkene, OneCoinDawidSkene, OnlineMulticlass
from consolidation._encoding import encode_ids, encode_votes
from consolidation._vote_matrix import TaskVoteMatrix, vote_matrix
from consolidation.synthetic import make_crowd

MODELS = [DawidSkene, OneCoinDawidSkene, OnlineMulticlass]


def test_scipy_kernels_are_found():
    # Without them every fit silently takes the slower `@` path: this says so.
    assert vote_matrix_module.SPARSE_KERNELS is not None


@pytest.mark.parametrize("model", MODELS)
def test_kernels_and_plain_products_give_the_same_fit(model, monkeypatch):
    t, w, y, _, _ = make_crowd(n_tasks=500, n_workers=25, votes_per_task=4, n_classes=4, seed=11)
    fast = model(n_iter=30, tol=0.0).fit(t, w, y)
    monkeypatch.setattr(vote_matrix_module, "SPARSE_KERNELS", None)
    plain = model(n_iter=30, tol=0.0).fit(t, w, y)
    assert (fast.labels_ == plain.labels_).all()
    assert np.allclose(fast.proba_, plain.proba_, atol=1e-5)


@pytest.mark.parametrize("model", MODELS)
def test_block_boundaries_do_not_change_the_fit(model, monkeypatch):
    t, w, y, truth, _ = make_crowd(n_tasks=300, n_workers=12, votes_per_task=3, n_classes=3, seed=12)
    gold = {k: int(truth[k]) for k in range(0, 300, 13)}
    fit = (lambda m: m.fit(t, w, y, gold=gold)) if model is not OnlineMulticlass else (lambda m: m.fit(t, w, y))
    whole = fit(model(n_iter=25, tol=0.0))
    monkeypatch.setattr(vote_matrix_module, "_BLOCK_TASKS", 7)  # many blocks, gold rows on their edges
    blocked = fit(model(n_iter=25, tol=0.0))
    assert (whole.labels_ == blocked.labels_).all()
    assert np.allclose(whole.proba_, blocked.proba_, atol=1e-6)
    if model is not OnlineMulticlass:
        pinned = np.searchsorted(blocked.tasks_, list(gold))
        assert (blocked.label_index_[pinned] == np.searchsorted(blocked.classes_, list(gold.values()))).all()


@pytest.mark.parametrize("model", [DawidSkene, OneCoinDawidSkene])
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_row_order_does_not_change_a_single_bit(model, seed):
    # Sums run in a fixed order (by task, then by worker), so float32 rounding cannot depend on
    # how the rows arrived.
    t, w, y, _, _ = make_crowd(n_tasks=60, n_workers=9, votes_per_task=4, seed=seed)
    perm = np.random.default_rng(seed).permutation(len(t))
    a = model(n_iter=15, tol=0.0).fit(t, w, y)
    b = model(n_iter=15, tol=0.0).fit(t[perm], w[perm], y[perm])
    assert np.array_equal(a.proba_, b.proba_)


def test_vote_matrix_is_the_same_whether_tasks_come_sorted_or_not():
    t, w, y, _, _ = make_crowd(n_tasks=50, n_workers=8, votes_per_task=3, seed=13, distinct_workers=False)
    perm = np.random.default_rng(0).permutation(len(t))
    grouped = vote_matrix(encode_votes(t, w, y))
    shuffled = vote_matrix(encode_votes(t[perm], w[perm], y[perm]))
    assert grouped.has_canonical_format and shuffled.has_canonical_format
    assert (grouped != shuffled).nnz == 0
    assert grouped.sum() == len(t)  # a worker voting twice on a task counts twice


def test_posterior_rows_sum_to_one_and_soft_counts_count_every_vote():
    t, w, y, _, _ = make_crowd(n_tasks=40, n_workers=6, votes_per_task=3, seed=14)
    votes = encode_votes(t, w, y)
    matrix = TaskVoteMatrix(votes, block_tasks=9)
    k = votes.n_classes
    log_obs = np.log(np.random.default_rng(1).dirichlet(np.ones(k), size=votes.n_workers * k))
    out = np.empty((votes.n_tasks, k), matrix.dtype)
    loglik, class_totals, soft = matrix.posterior(log_obs, np.full(k, -np.log(k)), out, next_soft=True)
    assert np.allclose(out.sum(axis=1), 1.0, atol=1e-6)
    assert np.allclose(class_totals, out.sum(axis=0), rtol=1e-5)
    assert soft.sum() == pytest.approx(len(t), rel=1e-5)
    assert np.isfinite(loglik) and loglik < 0


@settings(max_examples=40, deadline=None)
@given(
    values=st.lists(st.integers(-5, 40), min_size=1, max_size=60),
    dtype=st.sampled_from([np.int64, np.int32, np.uint16]),
)
def test_encode_ids_inverts_for_any_integer_ids(values, dtype):
    arr = np.asarray([v % 40 for v in values] if dtype is np.uint16 else values, dtype=dtype)
    uniques, codes = encode_ids(arr)
    assert (uniques[codes] == arr).all()
    assert (np.diff(uniques) > 0).all()
    assert codes.dtype == np.intp


@settings(max_examples=60, deadline=None)
@given(
    pool=st.lists(st.text(max_size=12), min_size=1, max_size=30),
    picks=st.lists(st.integers(0, 10**6), min_size=1, max_size=80),
    as_bytes=st.booleans(),
)
def test_hashed_string_ids_encode_as_np_unique_does(pool, picks, as_bytes):
    """Worker ids are mostly strings: hashed, their uniques and codes are exactly np.unique's (sorted by
    the strings, equal strings one id) for text of any width, empty and non-ASCII ids included."""
    from unittest import mock

    import consolidation._encoding as encoding

    values = [pool[i % len(pool)] for i in picks]
    arr = np.array([v.encode("utf-8") for v in values] if as_bytes else values)
    expected_uniques, expected_codes = np.unique(arr, return_inverse=True)
    with mock.patch.object(encoding, "_HASHED_STRINGS", 1):  # the hash path at any length
        uniques, codes = encode_ids(arr)
    assert uniques.dtype == arr.dtype
    assert uniques.tolist() == expected_uniques.tolist()
    assert codes.tolist() == expected_codes.reshape(-1).tolist()


def test_string_ids_whose_hashes_collide_are_still_told_apart():
    from unittest import mock

    import consolidation._encoding as encoding

    arr = np.array(["w-%d" % (i % 37) for i in range(5_000)])
    with mock.patch.object(encoding, "string_hash", lambda units: np.zeros(len(units), np.uint64)):
        uniques, codes = encode_ids(arr)
    assert len(uniques) == 37
    assert (uniques[codes] == arr).all() and (np.diff(codes[:37]) != 0).all()
    assert uniques.tolist() == sorted(set(arr.tolist()))


def test_ids_that_are_already_codes_are_not_copied_and_cannot_be_written():
    arr = np.array([2, 0, 1, 1, 0], dtype=np.intp)
    uniques, codes = encode_ids(arr)
    assert uniques.tolist() == [0, 1, 2] and codes.tolist() == arr.tolist()
    assert np.shares_memory(codes, arr)
    with pytest.raises(ValueError):
        codes[0] = 5
    assert arr.flags.writeable  # the caller's array is untouched
