"""Consensus rankings (CMDP portrait reordering) and pairwise-comparison strengths."""
from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
from scipy import stats

from consolidation._encoding import encode_ids
from consolidation._fitted import FitPredict


def _sorted_items(orders: Sequence[Sequence[Any]]) -> list:
    items = list(dict.fromkeys(x for order in orders for x in order))
    try:
        return sorted(items)
    except TypeError:
        return items


def _check_order(order, index: int) -> list:
    if isinstance(order, (str, bytes)):
        raise ValueError(f"order {index} must be a sequence of item ids, got a string {order!r}")
    order = list(order)
    if len(set(order)) != len(order):
        raise ValueError(f"order {index} repeats an item: {order!r}")
    return order


def preference_matrix(orders: Sequence[Sequence[Any]], items: Sequence[Any]) -> np.ndarray:
    """``P[i, j]`` = number of orders that put ``items[i]`` before ``items[j]``."""
    index = {x: i for i, x in enumerate(items)}
    m = len(items)
    pref = np.zeros((m, m))
    for order in orders:
        pos = np.array([index[x] for x in order], dtype=np.intp)
        if len(pos) < 2:
            continue
        upper = np.triu_indices(len(pos), 1)
        np.add.at(pref, (pos[upper[0]], pos[upper[1]]), 1.0)
    return pref


def kemeny_order(pref: np.ndarray) -> list[int]:
    """Exact Kemeny consensus by dynamic programming over subsets, O(2^m m^2).

    Maximises the number of agreeing (before, after) pairs; among optimal orders the choice is
    deterministic (it depends only on ``pref``).
    """
    m = len(pref)
    if m > 20:
        raise ValueError(f"exact Kemeny over {m} items is too expensive (2^m states); use at most 20")
    full = (1 << m) - 1
    row_sum = pref.sum(axis=1)
    best = np.full(1 << m, -np.inf)
    choice = np.full(1 << m, -1, dtype=np.intp)
    best[0] = 0.0
    # before_s[S, j] = sum of pref[j, i] for i in S, built incrementally from S without its low bit.
    before_s = np.zeros((1 << m, m))
    for s in range(1, 1 << m):
        low = (s & -s).bit_length() - 1
        before_s[s] = before_s[s & (s - 1)] + pref[:, low]
    for s in range(full + 1):
        if best[s] == -np.inf:
            continue
        for j in range(m):
            if s >> j & 1:
                continue
            nxt = s | (1 << j)
            # j goes right after the items of s: it is before every item not yet placed.
            value = best[s] + row_sum[j] - before_s[s, j]
            if value > best[nxt] + 1e-12:
                best[nxt] = value
                choice[nxt] = j
    order, s = [], full
    while s:
        j = int(choice[s])
        order.append(j)
        s &= ~(1 << j)
    return order[::-1]


def borda_order(orders: Sequence[Sequence[Any]], items: Sequence[Any]) -> list[int]:
    """Items by Borda score (m - 1 - position, summed over orders); ties by item order."""
    index = {x: i for i, x in enumerate(items)}
    score = np.zeros(len(items))
    for order in orders:
        for pos, x in enumerate(order):
            score[index[x]] += len(order) - 1 - pos
    return list(np.lexsort((np.arange(len(items)), -score)))


def position_agreement(orders: Sequence[Sequence[Any]], consensus: Sequence[Any]) -> np.ndarray:
    """Fraction of orders that put the consensus item at each position."""
    orders = [list(o) for o in orders]
    if not orders:
        return np.zeros(len(consensus))
    return np.array(
        [np.mean([len(o) > p and o[p] == x for o in orders]) for p, x in enumerate(consensus)], dtype=float
    )


def position_accuracy(order: Sequence[Any], truth: Sequence[Any]) -> float:
    """Fraction of positions where ``order`` has the true item (the CMDP human baseline)."""
    order, truth = list(order), list(truth)
    if len(order) != len(truth):
        raise ValueError(f"order and truth must rank the same number of items, got {len(order)} and {len(truth)}")
    return float(np.mean([a == b for a, b in zip(order, truth)])) if truth else float("nan")


def kendall_tau(order: Sequence[Any], truth: Sequence[Any]) -> float:
    """Kendall's tau-b between two orders of the same items (``scipy.stats.kendalltau``)."""
    order, truth = list(order), list(truth)
    if set(order) != set(truth):
        raise ValueError("order and truth must rank the same items")
    rank = {x: i for i, x in enumerate(truth)}
    return float(stats.kendalltau(np.arange(len(order)), [rank[x] for x in order]).statistic)


class _ConsensusRanking(FitPredict):
    _order: Callable[[list, list], Sequence[int]]  # each subclass's own: the consensus as indices into items

    def fit(self, tasks, workers, orders: Sequence[Sequence[Any]]):
        task_ids, t = encode_ids(tasks, "tasks")
        worker_ids, w = encode_ids(workers, "workers")
        orders = [_check_order(o, i) for i, o in enumerate(orders)]
        if not (len(t) == len(w) == len(orders)):
            raise ValueError(f"tasks, workers and orders must have the same length, "
                             f"got {len(t)}, {len(w)}, {len(orders)}")
        if len(t) == 0:
            raise ValueError("no votes: tasks, workers and orders are empty")
        by_task: list[list[int]] = [[] for _ in task_ids]
        for i, ti in enumerate(t.tolist()):
            by_task[ti].append(i)
        labels, agreement, n_workers = [], [], []
        for rows in by_task:
            task_orders = [orders[i] for i in rows]
            items = _sorted_items(task_orders)
            consensus = tuple(items[i] for i in self._order(task_orders, items))
            labels.append(consensus)
            agreement.append(position_agreement(task_orders, consensus))
            n_workers.append(len(rows))
        taus = np.array(
            [kendall_tau(o, labels[ti]) if len(o) > 1 and set(o) == set(labels[ti]) else np.nan
             for o, ti in zip(orders, t.tolist())]
        )
        valid = ~np.isnan(taus)
        counts = np.bincount(w[valid], minlength=len(worker_ids))
        sums = np.bincount(w[valid], taus[valid], minlength=len(worker_ids))
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        self.labels_ = labels
        self.position_agreement_ = agreement
        self.n_workers_ = np.asarray(n_workers)
        # The consensus is per task, so fits on disjoint sets of tasks combine by adding these.
        self.skill_sum_, self.skill_count_ = sums, counts
        with np.errstate(invalid="ignore", divide="ignore"):
            self.skills_ = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        return self


class KemenyRanking(_ConsensusRanking):
    r"""The order that disagrees with the fewest worker pairs (Kemeny consensus).

    .. math:: \hat\sigma = \arg\min_\sigma \sum_w d_K(\sigma, \sigma_w)

    with :math:`d_K` the number of discordant pairs (Kemeny 1959, "Mathematics without
    numbers"; Dwork et al. 2001, "Rank Aggregation Methods for the Web"). Exact, by dynamic
    programming over subsets, up to ``max_exact`` items (CMDP has 7); beyond it the Borda order
    is improved by adjacent swaps until no swap helps (a local Kemeny optimum). Per task:
    ``labels_`` (consensus, first = nearest), ``position_agreement_`` (fraction of workers with
    the consensus item at each position); ``skills_`` is each worker's mean Kendall tau with
    the consensus.

    Parameters
    ----------
    max_exact : int, default=8
        Most items solved exactly; longer lists: Borda then adjacent swaps.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : list of tuple
        Each task's consensus order (first = nearest).
    position_agreement_ : list of ndarray
        The fraction of workers with the consensus item at each position.
    n_workers_ : ndarray (n_tasks,)
        Orders per task.
    skills_ : ndarray (n_workers,)
        Each worker's mean Kendall tau with the consensus (NaN: none comparable).
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    """

    def __init__(self, max_exact: int = 8):
        self.max_exact = max_exact

    def _order(self, orders, items):
        pref = preference_matrix(orders, items)
        if len(items) <= self.max_exact:
            return kemeny_order(pref)
        return _adjacent_swaps(borda_order(orders, items), pref)


class BordaRanking(_ConsensusRanking):
    r"""Items ordered by Borda count: an item ``m - 1 - p`` points for every worker placing it at ``p``.

    .. math:: s_i = \sum_w (m_w - 1 - \operatorname{pos}_w(i))

    (Borda 1781; de Borda's method as in Dwork et al. 2001). Linear time, the fallback of
    :class:`KemenyRanking` for long lists. Ties go to the smaller item id. Same attributes as
    :class:`KemenyRanking`.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : list of tuple
        Each task's consensus order (first = nearest).
    position_agreement_ : list of ndarray
        The fraction of workers with the consensus item at each position.
    n_workers_ : ndarray (n_tasks,)
        Orders per task.
    skills_ : ndarray (n_workers,)
        Each worker's mean Kendall tau with the consensus (NaN: none comparable).
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    """

    def _order(self, orders, items):
        return borda_order(orders, items)


def _adjacent_swaps(order: list[int], pref: np.ndarray) -> list[int]:
    order = list(order)
    improved = True
    while improved:
        improved = False
        for p in range(len(order) - 1):
            a, b = order[p], order[p + 1]
            if pref[b, a] > pref[a, b]:
                order[p], order[p + 1] = b, a
                improved = True
    return order


class BradleyTerry(FitPredict):
    r"""Strengths from pairwise comparisons: ``P(i beats j) = p_i / (p_i + p_j)``.

    (Bradley & Terry 1952; fitted by the MM algorithm of Hunter 2004, "MM algorithms for
    generalized Bradley–Terry models", Ann. Statist. 32(1)). Every item also gets ``prior``
    virtual wins and losses against a reference item of strength 1, so that an item that always
    wins (or a disconnected comparison graph) still has a finite strength. ``scores_`` are log
    strengths (0 = as strong as the reference), ``labels_`` the items from strongest to weakest.

    Parameters
    ----------
    prior : float, default=0.1
        Virtual wins and losses of every item against a reference of strength 1.
    n_iter : int, default=1000
        Most MM iterations.
    tol : float, default=1e-9
        Stop once no log strength moves by more.

    Attributes
    ----------
    items_ : ndarray (n_items,)
        The item ids, sorted.
    scores_ : ndarray (n_items,)
        Log strengths (0: the reference).
    labels_ : ndarray (n_items,)
        The items, strongest first.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the strengths settled within ``tol`` before ``n_iter`` iterations ran out.

    Examples
    --------
    >>> bt = BradleyTerry().fit(winners=["a", "a", "b"], losers=["b", "c", "c"])
    >>> bt.labels_.tolist()
    ['a', 'b', 'c']
    """

    def __init__(self, prior: float = 0.1, n_iter: int = 1000, tol: float = 1e-9):
        self.prior = prior
        self.n_iter = n_iter
        self.tol = tol

    def fit(self, winners, losers) -> "BradleyTerry":
        winners, losers = list(winners), list(losers)
        if len(winners) != len(losers):
            raise ValueError(f"winners and losers must have the same length, got {len(winners)}, {len(losers)}")
        if not winners:
            raise ValueError("no comparisons")
        items, codes = encode_ids(winners + losers, "items")
        win, lose = codes[: len(winners)], codes[len(winners):]
        if (win == lose).any():
            raise ValueError("an item cannot be compared with itself")
        m = len(items)
        wins = np.bincount(win, minlength=m) + self.prior
        strength = np.ones(m)
        n_iter, converged = 0, False
        for _ in range(self.n_iter):
            n_iter += 1
            inv = 1.0 / (strength[win] + strength[lose])
            denom = np.bincount(win, inv, m) + np.bincount(lose, inv, m) + 2 * self.prior / (strength + 1.0)
            new = wins / denom
            done = np.abs(np.log(new) - np.log(strength)).max() < self.tol
            strength = new
            if done:
                converged = True
                break
        self.items_ = items
        self.scores_ = np.log(strength)
        self.n_iter_, self.converged_ = n_iter, converged
        self.labels_ = items[np.lexsort((np.arange(m), -self.scores_))]
        return self

    def predict_proba(self, first, second) -> float:
        """P(first beats second) under the fitted strengths."""
        index = {x: i for i, x in enumerate(self.items_.tolist())}
        return float(1.0 / (1.0 + np.exp(self.scores_[index[second]] - self.scores_[index[first]])))


def pairs_from_orders(orders: Sequence[Sequence[Any]]) -> tuple[list, list]:
    """Every (earlier, later) pair of every order, as (winners, losers) for :class:`BradleyTerry`."""
    winners, losers = [], []
    for order in orders:
        order = list(order)
        for i in range(len(order)):
            for j in range(i + 1, len(order)):
                winners.append(order[i])
                losers.append(order[j])
    return winners, losers
