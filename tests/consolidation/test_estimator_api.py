"""Every public aggregator speaks scikit-learn's estimator dialect, so a user can switch models without
reading their code: `fit_predict` is `fit` then the fitted result, `fit_predict_proba` is `fit` then
`proba_`, an iterative model says whether it converged, and the docstring documents each parameter and
fitted attribute (numpydoc `Parameters` / `Attributes`, as scikit-learn and crowd-kit do)."""
from __future__ import annotations

import inspect
import re

import numpy as np
import pytest

import consolidation
from consolidation.synthetic import make_crowd

PUBLIC = [getattr(consolidation, name) for name in consolidation.__all__]
AGGREGATORS = sorted((c for c in PUBLIC if inspect.isclass(c) and hasattr(c, "fit")), key=lambda c: c.__name__)


def _inputs():
    rng = np.random.default_rng(0)
    t, w, y, _, _ = make_crowd(n_tasks=40, n_workers=8, votes_per_task=5, n_classes=2, seed=3)
    n = len(t)
    values = rng.normal(y * 3.0, 1.0)
    selections = [{int(v), int(v) + 1} if i % 3 else {int(v)} for i, v in enumerate(y)]
    clicks = np.zeros((n, 2, 3))
    clicks[:, :, 0] = 50 + 10 * (t[:, None] % 4) + rng.normal(0, 1, (n, 2))
    clicks[:, :, 1] = 40 + rng.normal(0, 1, (n, 2))
    clicks[:, :, 2] = 2
    orders = [list(rng.permutation(["a", "b", "c", "d"])) for _ in range(n)]
    winners = ["a", "a", "b", "c", "a", "b", "d", "c"]
    losers = ["b", "c", "c", "d", "d", "a", "c", "a"]
    label = (t, w, y)
    return {
        "AutoLabelModel": label, "BayesianDawidSkene": label, "DawidSkene": label, "GLAD": label,
        "KOS": label, "MACE": label, "MajorityVote": label, "OneCoinDawidSkene": label, "OnlineBinary": label,
        "OnlineMulticlass": label, "Wawa": label, "ZeroBasedSkill": label,
        "KofN": (t, w, y == 1), "SetKofN": (t, w, selections), "MultiLabelAgreement": (t, w, selections),
        "NumericMean": (t, w, values), "NumericMedian": (t, w, values), "NumericRobustMean": (t, w, values),
        "WorkerBiasNoise": (t, w, values), "CircularMean": (t, w, (y * 90.0 + rng.normal(0, 5, n)) % 360),
        "PartClicks": (t, w, clicks), "KemenyRanking": (t, w, orders), "BordaRanking": (t, w, orders),
        "BradleyTerry": (winners, losers),
    }


INPUTS = _inputs()


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and (np.array_equal(a, b, equal_nan=a.dtype.kind == "f") or bool((a == b).all()))
    return [np.asarray(x).tolist() for x in a] == [np.asarray(x).tolist() for x in b]


def _iterative(cls) -> bool:
    return "n_iter" in inspect.signature(cls.__init__).parameters


def test_every_public_aggregator_has_inputs_here():
    # A new aggregator fails here until it is given inputs, so every check below covers it.
    assert sorted(INPUTS) == [cls.__name__ for cls in AGGREGATORS]


@pytest.mark.parametrize("cls", AGGREGATORS, ids=lambda cls: cls.__name__)
def test_fit_predict_is_fit_then_the_result(cls):
    args = INPUTS[cls.__name__]
    fitted = cls().fit(*args)
    assert _same(cls().fit_predict(*args), getattr(fitted, cls._prediction))
    if hasattr(fitted, "proba_"):
        np.testing.assert_array_equal(cls().fit_predict_proba(*args), fitted.proba_)
    else:
        assert not hasattr(cls, "fit_predict_proba"), f"{cls.__name__} has fit_predict_proba but sets no proba_"


@pytest.mark.parametrize("cls", [c for c in AGGREGATORS if _iterative(c)], ids=lambda cls: cls.__name__)
def test_iterative_models_say_whether_they_converged(cls):
    args = INPUTS[cls.__name__]
    model = cls().fit(*args)
    assert isinstance(model.converged_, bool) and 0 <= model.n_iter_ <= model.n_iter
    # Stopping early means the rule was met; not converging means every iteration ran.
    assert model.converged_ or model.n_iter_ == model.n_iter
    assert not model.n_iter_ < model.n_iter or model.converged_
    if "tol" in inspect.signature(cls.__init__).parameters:
        # A tolerance no change can meet (CircularMean iterates only when it learns a worker model).
        iterating = {"estimate_bias": True} if cls is consolidation.CircularMean else {}
        never = cls(n_iter=3, tol=-1.0, **iterating).fit(*args)
        assert never.converged_ is False and never.n_iter_ == 3


def test_a_clean_crowd_converges_and_a_cut_short_fit_says_it_did_not():
    args = INPUTS["DawidSkene"]
    for cls in (consolidation.DawidSkene, consolidation.GLAD, consolidation.OnlineMulticlass):
        assert cls().fit(*args).converged_, cls.__name__
        assert not cls(n_iter=2, tol=0.0).fit(*args).converged_, cls.__name__


def _section(doc: str, title: str) -> list[str]:
    """The names documented in a numpydoc section (`name : type` lines)."""
    doc = inspect.cleandoc(doc)
    match = re.search(rf"^{title}\n-{{{len(title)}}}\n(.*?)(?=^\w[\w ]*\n-+\n|\Z)", doc, re.M | re.S)
    assert match, f"no {title} section"
    names = []
    for line in match.group(1).splitlines():
        head = re.match(r"^([A-Za-z_][\w, ]*?) :", line)
        if head:
            names += [n.strip() for n in head.group(1).split(",")]
    return names


@pytest.mark.parametrize("cls", AGGREGATORS, ids=lambda cls: cls.__name__)
def test_docstring_documents_every_parameter_and_fitted_attribute(cls):
    doc = cls.__doc__ or ""
    params = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "args", "kwargs")]
    documented = _section(doc, "Parameters") if params else []
    assert sorted(set(params) - set(documented)) == [], "parameters without a line in Parameters"
    fitted = cls().fit(*INPUTS[cls.__name__])
    if cls is consolidation.AutoLabelModel:  # it copies the chosen model's: documented there
        attributes = ["chosen_", "criterion_", "scores_", "reason_", "model_"]
    else:
        attributes = [a for a in vars(fitted) if a.endswith("_") and not a.startswith("_")]
    assert sorted(set(attributes) - set(_section(doc, "Attributes"))) == [], "fitted attributes not documented"
