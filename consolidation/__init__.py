"""Consolidation of crowd answers: pure numpy/scipy models, ids in, arrays out.

Every aggregator follows scikit-learn's estimator style: hyper-parameters in the constructor,
``fit(tasks, workers, labels)`` over three equal-length sequences of hashable ids returns
``self``, fitted attributes end in ``_`` (``tasks_``, ``labels_``, ``proba_``, ``skills_``);
``fit_predict`` (and ``fit_predict_proba`` where there is a ``proba_``) fit and return the result;
iterative models set ``n_iter_`` and ``converged_``. Each class documents its parameters and
fitted attributes (numpydoc). The loops they share live in the private ``_kernels`` and
``_vote_matrix`` modules.
"""
from consolidation.agreement import (
    fleiss_kappa,
    fleiss_kappa_from_counts,
    kofn_precision_recall,
    krippendorff_alpha,
    set_kofn_precision_recall,
    vote_table,
    worker_accuracy,
)
from consolidation.auto import AutoLabelModel
from consolidation.circular import CircularMean, circular_mean, circular_std
from consolidation.dawid_skene import BayesianDawidSkene, DawidSkene, OneCoinDawidSkene
from consolidation.glad import GLAD
from consolidation.kofn import KofN, MultiLabelAgreement, SetKofN
from consolidation.kos import KOS
from consolidation.mace import MACE
from consolidation.majority_vote import MajorityVote
from consolidation.numeric import NumericMean, NumericMedian, NumericRobustMean, WorkerBiasNoise
from consolidation.online import OnlineBinary, OnlineMulticlass
from consolidation.part_clicks import PartClicks
from consolidation.ranking import (
    BordaRanking,
    BradleyTerry,
    KemenyRanking,
    kendall_tau,
    pairs_from_orders,
    position_accuracy,
    position_agreement,
)
from consolidation.replay import ReplayResult, replay
from consolidation.weighted_vote import Wawa, ZeroBasedSkill

__all__ = [
    "AutoLabelModel",
    "GLAD",
    "KOS",
    "MACE",
    "NumericMean",
    "NumericMedian",
    "NumericRobustMean",
    "Wawa",
    "WorkerBiasNoise",
    "ZeroBasedSkill",
    "BayesianDawidSkene",
    "BordaRanking",
    "BradleyTerry",
    "CircularMean",
    "DawidSkene",
    "KemenyRanking",
    "KofN",
    "MajorityVote",
    "MultiLabelAgreement",
    "OneCoinDawidSkene",
    "OnlineBinary",
    "OnlineMulticlass",
    "PartClicks",
    "ReplayResult",
    "SetKofN",
    "circular_mean",
    "circular_std",
    "fleiss_kappa",
    "fleiss_kappa_from_counts",
    "kendall_tau",
    "kofn_precision_recall",
    "krippendorff_alpha",
    "pairs_from_orders",
    "position_accuracy",
    "position_agreement",
    "replay",
    "set_kofn_precision_recall",
    "vote_table",
    "worker_accuracy",
]
