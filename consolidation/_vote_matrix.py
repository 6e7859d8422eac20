"""The vote matrix the EM models iterate over: in memory (`TaskVoteMatrix`) or spilled to a
temporary file one block of tasks at a time (`SpilledTaskVoteMatrix`), with the fused E step over
its blocks. Private: the models' `fit` and `fit_blocks` are the API."""
from __future__ import annotations

import tempfile
from types import SimpleNamespace
from typing import Iterator, cast

import numpy as np
from scipy import sparse

from consolidation._encoding import Votes, bincount
from consolidation._kernels import SPARSE_KERNELS, softmax_rows_inplace

# Rows per E-step block: a block's (K, rows) scores stay in L2 cache (1.3 MB at K = 5, float32),
# so the softmax costs no memory traffic; only the (n_tasks, K) posteriors are written out.
_BLOCK_TASKS = 65_536

# EM arithmetic precision. float32 halves the memory traffic of every pass over the votes (the
# fit is memory-bound) and its rounding (1e-7 relative) is far below the sampling noise of any
# crowd; sums run in a fixed order (votes sorted by task, then by worker), so fits stay
# deterministic and independent of the order of the rows. Fitted attributes are float64.
_EM_DTYPE = np.float32


def vote_matrix(votes: Votes, dtype=np.float64) -> sparse.csr_matrix:
    """Sparse `(n_tasks, n_workers * n_classes)` count of votes: column `w * K + y`.

    One product with it sums anything over a task's votes (E step); one product with its
    transpose sums anything over a worker's votes per given label (M step). Canonical (indices
    sorted within each row, duplicates summed), with int32 indices whenever they fit.
    """
    k = votes.n_classes
    n_tasks, n_cols, n_votes = votes.n_tasks, votes.n_workers * k, len(votes.t)
    index = np.int32 if max(n_votes, n_cols, n_tasks) < np.iinfo(np.int32).max else np.int64
    cols = np.multiply(votes.w, k, dtype=index)
    np.add(cols, votes.y, out=cols, casting="same_kind")
    t = votes.t
    if n_votes and not _is_sorted(t):
        # scipy's COO -> CSR conversion is a counting sort by row (no comparison sort). Codes
        # that are int32 already (OnlineMulticlass keeps its codes so) are read without a copy.
        matrix = sparse.csr_matrix(
            (np.ones(n_votes, dtype), (t.astype(index, copy=False), cols)), shape=(n_tasks, n_cols)
        )
    else:
        indptr = np.zeros(n_tasks + 1, dtype=index)
        np.cumsum(bincount(t, minlength=n_tasks), out=indptr[1:])
        matrix = sparse.csr_matrix((np.ones(n_votes, dtype), cols, indptr), shape=(n_tasks, n_cols))
    del cols  # the matrix has its own indices now (the COO -> CSR path), or shares them
    matrix.sum_duplicates()
    return matrix


def _is_sorted(values: np.ndarray, chunk: int = 1 << 20) -> bool:
    """Non-decreasing? In chunks, so that no temporary grows with the number of votes."""
    for start in range(0, len(values) - 1, chunk):
        part = values[start : start + chunk + 1]
        if not (part[1:] >= part[:-1]).all():
            return False
    return True


class TaskVoteMatrix:
    """The vote matrix, cut into blocks of tasks, with what both EM steps need; built once per fit.

    Per block of tasks and EM iteration: the E step sums each task's log-likelihoods
    (``block @ log_obs``, one class at a time into rows of a `(K, tasks)` buffer that stays in
    cache), normalises them there, and, while the block is still in cache, adds its posteriors
    into the next M step's per-worker soft counts (``block.T @ proba``). Each is a fixed-order
    loop in scipy's C code, one pass over the block's votes; no array that grows with the votes
    or the tasks is allocated per iteration.
    """

    _block_out: np.ndarray  # a SpilledTaskVoteMatrix's one-block posteriors (its `out` is None)

    def __init__(self, votes: Votes, dtype=None, block_tasks: int | None = None, kernels="auto"):
        self.dtype = np.dtype(dtype or _EM_DTYPE)
        self.n_classes = k = votes.n_classes
        self.n_tasks = votes.n_tasks
        self.matrix = vote_matrix(votes, self.dtype)
        self.matrix_t = self.matrix.T
        self.n_groups = self.matrix.shape[1]
        self.block_tasks = block_tasks = block_tasks or _BLOCK_TASKS
        self.kernels = SPARSE_KERNELS if isinstance(kernels, str) and kernels == "auto" else kernels
        m, indptr = self.matrix, self.matrix.indptr
        # (start, stop, indptr, indices, data) of each block of tasks; indices and data are views.
        self.blocks = []
        for start in range(0, self.n_tasks, block_tasks):
            stop = min(start + block_tasks, self.n_tasks)
            lo, hi = indptr[start], indptr[stop]
            self.blocks.append((start, stop, indptr[start : stop + 1] - lo, m.indices[lo:hi], m.data[lo:hi]))
        self._buffers(min(block_tasks, max(self.n_tasks, 1)))
        self._soft = np.zeros((self.n_groups, k), self.dtype)

    def _buffers(self, size: int) -> None:
        """The E step's per-block buffers, for blocks of up to `size` tasks."""
        self._scores = np.empty((self.n_classes, size), self.dtype)
        self._peak, self._total = np.empty(size, self.dtype), np.empty(size, self.dtype)

    def _blocks(self) -> Iterator[tuple]:
        """`(start, stop, indptr, indices, data)` of each block of tasks, in task order."""
        return iter(self.blocks)

    def soft_counts(self, proba: np.ndarray) -> np.ndarray:
        """`(n_workers * K observed, K true)` expected vote counts, float64."""
        proba = np.ascontiguousarray(proba, dtype=self.dtype)
        return np.asarray(self.matrix_t @ proba, dtype=np.float64)

    def posterior(self, log_obs, log_prior, out: np.ndarray | None, gold=None, next_soft: bool = False):
        """E step: write `P(z_j = k | votes)` into `out` `(n_tasks, K)`, `self.dtype`.

        `log_obs[w * K + l, k] = log P(vote l | true k)` for worker `w`; `gold = (rows, labels)`
        pins those tasks' posteriors. Returns `(log-likelihood, class totals, soft)`: the sum of
        the log normalisers (before pinning), the posteriors summed over tasks (after pinning)
        and, with `next_soft`, the soft counts of `out` for the next M step (else None). With
        `out=None` (a `SpilledTaskVoteMatrix`) no posterior is kept: the soft counts are all the next
        M step needs.
        """
        k, kernels = self.n_classes, self.kernels
        if kernels is not None:
            table = np.ascontiguousarray(np.asarray(log_obs).T, dtype=self.dtype)  # (K, n_groups)
        else:
            table = np.ascontiguousarray(log_obs, dtype=self.dtype)
        prior = np.asarray(log_prior, dtype=np.float64)
        gold_rows, gold_labels = gold if gold is not None else (np.empty(0, np.intp), np.empty(0, np.intp))
        order = np.argsort(gold_rows, kind="stable")
        gold_rows, gold_labels = gold_rows[order], gold_labels[order]
        fused = kernels is not None and next_soft
        if fused and out is not None and (out.dtype != self.dtype or not out.flags.c_contiguous):
            raise ValueError(f"out must be a C-contiguous {self.dtype} array, got {out.dtype}")
        blockwise_soft = next_soft and not fused and out is None  # no `out` to multiply at the end
        if fused or blockwise_soft:
            soft = self._soft
            soft.fill(0)
        loglik, class_totals = 0.0, np.zeros(k)
        for start, stop, indptr, indices, data in self._blocks():
            n = stop - start
            scores, peak, total = self._scores[:, :n], self._peak[:n], self._total[:n]
            if kernels is not None:
                for c in range(k):  # scores[c] = prior[c] + block @ table[c]
                    scores[c].fill(prior[c])
                    kernels[0](n, self.n_groups, indptr, indices, data, table[c], scores[c])
            else:
                block = sparse.csr_matrix((data, indices, indptr), shape=(n, self.n_groups))
                np.add(block @ table, prior.astype(self.dtype), out=scores.T)
            softmax_rows_inplace(scores, peak, total)
            loglik += float(total.sum(dtype=np.float64))
            lo, hi = np.searchsorted(gold_rows, (start, stop))
            if hi > lo:
                scores[:, gold_rows[lo:hi] - start] = 0
                scores[gold_labels[lo:hi], gold_rows[lo:hi] - start] = 1
            class_totals += scores.sum(axis=1, dtype=np.float64)
            block_out = out[start:stop] if out is not None else self._block_out[:n]
            block_out[...] = scores.T
            if fused:  # soft += block.T @ block_out, while both are in cache
                kernels[1](self.n_groups, n, k, indptr, indices, data, block_out.reshape(-1), soft.reshape(-1))
            elif blockwise_soft:
                block = sparse.csr_matrix((data, indices, indptr), shape=(n, self.n_groups))
                soft += block.T @ block_out
        if not next_soft:
            return loglik, class_totals, None
        if fused or blockwise_soft:
            return loglik, class_totals, soft.astype(np.float64)
        assert out is not None  # `out is None` with `next_soft` and not fused is `blockwise_soft`
        return loglik, class_totals, self.soft_counts(out)


class SpilledTaskVoteMatrix(TaskVoteMatrix):
    """A `TaskVoteMatrix` built one block of whole tasks at a time (`add`) and kept in a temporary
    file: each pass reads one block back at a time, so an EM over it holds one block's votes and
    the per-worker tables, however many votes there are (a service export of 10^7 votes). Each
    block keeps its tasks' ids (`task_ids`) for the results; `blocks` holds where each one is."""

    def __init__(self, n_classes: int, dtype=np.float64, kernels="auto"):
        self.dtype = np.dtype(dtype)
        self.n_classes = n_classes
        self.n_tasks = self.n_votes = self.n_workers = 0
        self.block_tasks = 0
        self.kernels = SPARSE_KERNELS if isinstance(kernels, str) and kernels == "auto" else kernels
        self.blocks: list[tuple] = []  # (start, stop, offset, nnz, indptr, indices and ids dtypes)
        self._file = tempfile.TemporaryFile(prefix="crowdset-votes-")

    @property
    def n_groups(self) -> int:
        return self.n_workers * self.n_classes

    def add(self, task_ids: np.ndarray, t: np.ndarray, w: np.ndarray, y: np.ndarray) -> None:
        """Append the votes of `len(task_ids)` new tasks: `t` indexes `task_ids`, `w` and `y` are
        worker and label codes (workers numbered across blocks, from 0)."""
        n = len(task_ids)
        if n == 0:
            return
        self.n_workers = max(self.n_workers, int(w.max()) + 1 if len(w) else 0)
        # The codes and sizes are all that `vote_matrix` reads of a `Votes`.
        codes = SimpleNamespace(n_classes=self.n_classes, n_tasks=n, n_workers=self.n_workers, t=t, w=w, y=y)
        block = vote_matrix(cast(Votes, codes), self.dtype)
        task_ids = np.asarray(task_ids)
        offset = self._file.seek(0, 2)
        for array in (block.indptr, block.indices, block.data, task_ids):
            array.tofile(self._file)
        self.blocks.append((self.n_tasks, self.n_tasks + n, offset, block.nnz, block.indptr.dtype, block.indices.dtype,
                            task_ids.dtype))
        self.n_tasks += n
        self.n_votes += len(t)
        if n > self.block_tasks:
            self.block_tasks = n
            self._buffers(n)

    def _buffers(self, size: int) -> None:
        super()._buffers(size)
        self._block_out = np.empty((size, self.n_classes), self.dtype)  # one block's posteriors

    def _read(self, meta: tuple) -> tuple:
        start, stop, offset, nnz, pointers, index, ids = meta
        fh = self._file
        fh.seek(offset)
        indptr = np.fromfile(fh, pointers, stop - start + 1)
        indices = np.fromfile(fh, index, nnz)
        data = np.fromfile(fh, self.dtype, nnz)
        return start, stop, indptr, indices, data, np.fromfile(fh, ids, stop - start)

    def _blocks(self) -> Iterator[tuple]:
        for meta in self.blocks:
            yield self._read(meta)[:5]

    def block_matrices(self) -> Iterator[tuple[np.ndarray, sparse.csr_matrix]]:
        """`(task ids, the block's vote matrix)` of each block, in order."""
        for meta in self.blocks:
            start, stop, indptr, indices, data, task_ids = self._read(meta)
            yield task_ids, sparse.csr_matrix((data, indices, indptr), shape=(stop - start, self.n_groups))

    def posterior(self, log_obs, log_prior, out=None, gold=None, next_soft: bool = False):
        """`TaskVoteMatrix.posterior` without `out` (no array of every task's posteriors)."""
        if out is not None:
            raise ValueError("a spilled vote matrix keeps no posteriors: pass out=None")
        # The soft counts are sized for the workers of every block added so far.
        if getattr(self, "_soft", None) is None or self._soft.shape[0] != self.n_groups:
            self._soft = np.zeros((self.n_groups, self.n_classes), self.dtype)
        return super().posterior(log_obs, log_prior, None, gold, next_soft)

    def close(self) -> None:
        self._file.close()
