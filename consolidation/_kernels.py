"""The loops every model is built from: counting votes a chunk at a time, row softmaxes, scipy's
sparse-product kernels with outputs we own, and tie breaking. Private: the models are the API.

Each choice here has a measured reason in docs/performance.md ("Consolidation" section)."""
from __future__ import annotations

import numpy as np

from consolidation._encoding import Votes, written_zeros

CHUNK = 1 << 18  # most votes a pass: the per-vote temporaries (2 MB) are allocated once and stay in cache
SMALL_CHUNK = 1 << 14  # fewest: a smaller crowd's buffers are mostly memory the process has not touched yet


def chunk_size(n: int) -> int:
    """Votes a pass, for `n` votes. A buffer first touched costs ~1 ms per MB in page faults here
    (10^5 votes: a 2^18-vote buffer of intp cost more than the counting in a fresh process), while
    every chunk costs a few numpy calls: 1/32 of the votes bounds both, between the two limits."""
    return max(1, min(CHUNK, max(SMALL_CHUNK, n // 32)))


def key_buffer(n: int, n_bins: int = 0) -> np.ndarray:
    """The intp buffer a pass over `n` votes computes each chunk's keys into; `n_bins`: the table a
    chunk's `np.bincount` fills, which a chunk is at least as long as (see `agreement_counts`)."""
    return np.empty(min(max(chunk_size(n), n_bins), n), dtype=np.intp)


def _chunks(n: int, chunk: int):
    for start in range(0, n, chunk):
        yield start, min(start + chunk, n)


def vote_counts(t: np.ndarray, y: np.ndarray, n_tasks: int, n_classes: int, weights=None,
                key: np.ndarray | None = None) -> np.ndarray:
    """`(n_tasks, n_classes)` table of (weighted) votes per task and label.

    A chunk of votes at a time: over the whole crowd, the flat key of every vote, bincount's integer
    table and its float copy were 24 bytes a vote of fresh memory, which cost more than the counting at
    10^7 votes (docs/performance.md, "Majority vote touches a third of the pages"). `key`: a `key_buffer(len(t))`
    (or a longer one) to use (and fill) instead of a new one. Unweighted counts are int32: half
    the table's memory (and first-touch faults) of floats."""
    unweighted = weights is None and len(t) < np.iinfo(np.int32).max
    flat = written_zeros(n_tasks * n_classes, np.int32 if unweighted else float)
    chunk = chunk_size(len(t))
    key = key_buffer(len(t)) if key is None else key
    one = flat.dtype.type(1)  # a Python 1 sends int32's np.add.at down a casting loop 40x slower
    for start, stop in _chunks(len(t), chunk):
        k = key[:stop - start]
        np.multiply(t[start:stop], n_classes, out=k)
        k += y[start:stop]
        np.add.at(flat, k, one if weights is None else weights[start:stop])
    return flat.reshape(n_tasks, n_classes)


def agreement_counts(best: np.ndarray, t: np.ndarray, w: np.ndarray, y: np.ndarray,
                     n_workers: int, key: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per worker, `(votes that chose their task's best label, votes)`: one integer count of
    `2 * worker + agreed` a chunk of votes at a time (no float weights, no second pass for the votes).
    A chunk is at least as long as the table, as each chunk's bincount fills all of it: 10^7 votes of
    10^6 workers took 38 passes over 2*10^6 slots, 151-165 against 91-105 ms. `key`: a
    `key_buffer(len(t), 2 * n_workers)` to use instead of a new one."""
    both = np.zeros(2 * n_workers, dtype=np.intp)
    chunk = max(chunk_size(len(t)), 2 * n_workers)
    key = key_buffer(len(t), 2 * n_workers) if key is None else key
    agreed = np.empty(min(chunk, len(t)), dtype=bool)
    for start, stop in _chunks(len(t), chunk):
        a, k = agreed[: stop - start], key[: stop - start]
        np.take(best, t[start:stop], out=k, mode="clip")  # valid codes; "raise" would copy through a buffer
        np.equal(k, y[start:stop], out=a)  # the buffer holds each vote's best label, then its key
        np.multiply(w[start:stop], 2, out=k)
        k += a
        both += np.bincount(k, minlength=2 * n_workers)
    agree = both[1::2]
    return agree.astype(float), both[0::2] + agree


def break_ties(scores: np.ndarray, tie_break: str, random_state) -> np.ndarray:
    """Index of the best column per row; ties go to the first column or to a seeded random one."""
    if tie_break == "first":
        return scores.argmax(axis=1)
    if tie_break != "random":
        raise ValueError(f"tie_break must be 'first' or 'random', got {tie_break!r}")
    rng = np.random.default_rng(random_state)
    best = scores.max(axis=1, keepdims=True)
    noise = rng.random(scores.shape)
    return np.where(scores >= best, noise, -1.0).argmax(axis=1)


def load_sparse_kernels():
    """scipy's C loops behind ``sparse @ dense``, called with outputs we own, or None.

    Through ``@`` every product allocates and zeroes a fresh result, which at 10^5 votes costs
    more than the product itself and at 10^7 faults in megabytes per iteration. The kernels
    accumulate into a given array (``y += A @ x``). They are scipy internals, so they are
    checked on a small product once and every fit falls back to ``@`` without them.
    """
    try:
        from scipy.sparse import _sparsetools

        csr_matvec, csc_matvecs = _sparsetools.csr_matvec, _sparsetools.csc_matvecs
        indptr, indices = np.array([0, 2, 3], np.int32), np.array([0, 1, 1], np.int32)
        data, x = np.ones(3, np.float32), np.array([1.0, 2.0], np.float32)
        y = np.full(2, 0.5, np.float32)
        csr_matvec(2, 2, indptr, indices, data, x, y)
        y2 = np.zeros(4, np.float32)
        csc_matvecs(2, 2, 2, indptr, indices, data, np.arange(4, dtype=np.float32), y2)
        if y.tolist() == [3.5, 2.5] and y2.tolist() == [0.0, 1.0, 2.0, 4.0]:
            return csr_matvec, csc_matvecs
    except Exception:  # pragma: no cover - depends on the installed scipy
        pass
    return None  # pragma: no cover


SPARSE_KERNELS = load_sparse_kernels()


def softmax_rows_inplace(scores: np.ndarray, peak: np.ndarray, total: np.ndarray) -> None:
    """Normalise `(K, n)` log scores in place over axis 0; `total` gets the log normalisers.

    Row by row (K passes over n contiguous values): with few classes and many tasks, numpy's
    reductions over a short axis (and `scipy.special.logsumexp`) cost several times more.
    """
    np.copyto(peak, scores[0])
    for row in scores[1:]:
        np.maximum(peak, row, out=peak)
    scores -= peak
    np.exp(scores, out=scores)
    np.copyto(total, scores[0])
    for row in scores[1:]:
        total += row
    scores /= total
    np.log(total, out=total)
    total += peak


def normalise_log(log_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise softmax in log space; returns `(posteriors, log normalisers)`."""
    scores = np.array(np.atleast_2d(log_scores).T, dtype=float, order="C")
    peak, total = np.empty(scores.shape[1]), np.empty(scores.shape[1])
    softmax_rows_inplace(scores, peak, total)
    return scores.T, total


def softmax_rows(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise softmax of log scores: `(posteriors, log normalisers)`."""
    peak = scores.max(axis=1, keepdims=True)
    e = np.exp(scores - peak)
    total = e.sum(axis=1, keepdims=True)
    return e / total, (np.log(total) + peak).ravel()


def weighted_counts(votes: Votes, weights: np.ndarray | None = None) -> np.ndarray:
    """`(n_tasks, K)` sums of `weights` (one per vote; 1 without) by task and label."""
    k = votes.n_classes
    flat = np.bincount(votes.t * k + votes.y, weights=weights, minlength=votes.n_tasks * k)
    return flat.reshape(votes.n_tasks, k)
