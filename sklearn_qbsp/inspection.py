"""Feature influence of a distilled policy: which state features drive its Q-values and actions.

The thesis (tables 4.8 and 4.9) compares three views of influence: the tree's impurity
importance, permutation importance, and the oracle network's Integrated Gradients.
:func:`feature_influence` computes the tree's side from arrays (states and the oracle's
Q-values) and takes the network's attributions as an optional input, so this module needs
neither torch nor gymnasium; :func:`sklearn_qbsp.rl.influence.policy_influence` adds the
Integrated Gradients of a torch oracle. The result, a :class:`FeatureInfluence`, holds the
relative importances (each column sums to one), their ranks, and the rank agreement between
the tree's columns and the network's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import kendalltau, rankdata, spearmanr
from sklearn.base import is_classifier
from sklearn.inspection import permutation_importance
from sklearn.utils.validation import check_array, check_is_fitted

from .export import _checked_names

#: Column labels of the influence table, in table order; first the abbreviations of the thesis
#: (*Policy Extraction via Online Q-Value Distillation*).
METHOD_LABELS = {
    "impurity": "GI (tree impurity)",
    "permutation_fidelity": "MDA (Q-fidelity)",
    "permutation_agreement": "MDA (action agreement)",
    "ig_q": "IG (oracle, greedy Q)",
    "ig_gap": "IG (oracle, action gap)",
}


def action_scores(estimator, X) -> np.ndarray:
    """What a fitted Q-model ranks its actions by, as an (n_samples, n_outputs) array.

    ``predict_advantage`` for a dueling model (its action does not depend on the value tree),
    ``predict`` otherwise.
    """
    scores = (estimator.predict_advantage(X) if hasattr(estimator, "predict_advantage")
              else estimator.predict(X))
    return np.asarray(scores).reshape(len(X), -1)


def estimator_greedy_actions(estimator, X) -> np.ndarray:
    """The greedy action of a fitted Q-model (or an action classifier) on each state.

    The argmax of :func:`action_scores`, ties to the lowest action as in :func:`numpy.argmax`;
    a classifier's ``predict`` (its classes are the actions).
    """
    if is_classifier(estimator):
        return np.asarray(estimator.predict(X)).astype(np.int64)
    scores = action_scores(estimator, X)
    if scores.shape[1] < 2:
        raise ValueError("greedy actions need a model with one output per action "
                         f"(predictions of shape (n, n_actions)), got shape {scores.shape}")
    return scores.argmax(axis=1)


def q_fidelity_score(estimator, X, Q) -> float:
    """Minus the mean absolute error of the model's Q-values against the oracle's ``Q``.

    A scorer (``scorer(estimator, X, y)``, greater is better) for
    :func:`sklearn.inspection.permutation_importance` and model selection.
    """
    prediction = np.asarray(estimator.predict(X)).reshape(np.shape(Q))
    return -float(np.mean(np.abs(prediction - Q)))


def action_agreement_score(estimator, X, Q) -> float:
    """Share of states on which the model's greedy action is the oracle's (argmax of ``Q``).

    A scorer (``scorer(estimator, X, y)``, greater is better).
    """
    return float(np.mean(estimator_greedy_actions(estimator, X) == np.asarray(Q).argmax(axis=1)))


def _relative(values: np.ndarray) -> np.ndarray:
    """Importances normalised to sum to one, as the thesis does; negative ones count as zero.

    A permutation importance below zero means that shuffling the feature happened to help on
    this sample: no influence, not a negative one.
    """
    values = np.clip(np.asarray(values, dtype=np.float64), 0.0, None)
    total = values.sum()
    return values / total if total > 0 else values


@dataclass(frozen=True)
class FeatureInfluence:
    """Relative importance of each feature by several methods, with ranks and agreement.

    Attributes
    ----------
    feature_names : list of str
        The features, in column order of the states.
    relative : dict of str to ndarray of shape (n_features,)
        Relative importances by method (keys of :data:`METHOD_LABELS`), each summing to one.
    raw : dict of str to ndarray of shape (n_features,)
        The importances before normalisation: the impurity share, the mean decrease of the
        score over the permutation repeats, the mean absolute attribution.
    spread : dict of str to ndarray of shape (n_features,)
        Standard deviation of the permutation decreases over the repeats (permutation methods
        only), in the units of ``raw``.
    baselines : dict of str to float
        The unpermuted score of each permutation method (minus the MAE for fidelity, the
        agreement share for agreement).
    """

    feature_names: list[str]
    relative: dict[str, np.ndarray]
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    spread: dict[str, np.ndarray] = field(default_factory=dict)
    baselines: dict[str, float] = field(default_factory=dict)

    @property
    def methods(self) -> list[str]:
        """The methods present, in table order."""
        return [m for m in METHOD_LABELS if m in self.relative] + [
            m for m in self.relative if m not in METHOD_LABELS]

    @property
    def ranks(self) -> dict[str, np.ndarray]:
        """Rank of each feature by method: 1 is the most important; ties share the best rank."""
        return {m: rankdata(-self.relative[m], method="min").astype(int) for m in self.methods}

    def rank_agreement(self, tree_methods: Sequence[str] | None = None,
                       network_methods: Sequence[str] | None = None) -> list[dict]:
        """How well the tree's ranking of the features matches the network's.

        Parameters
        ----------
        tree_methods, network_methods : sequence of str, default=None
            The columns to compare; the tree's (impurity and permutation) and the network's
            (Integrated Gradients) present when omitted.

        Returns
        -------
        rows : list of dict
            One per pair: ``tree``, ``network``, Spearman's ``spearman`` and Kendall's
            ``kendall`` rank correlation of the relative importances (1 = same order),
            ``same_top`` (both name the same most important feature) and ``same_order``
            (identical ranks).
        """
        tree_methods = tree_methods or [m for m in self.methods if not m.startswith("ig")]
        network_methods = network_methods or [m for m in self.methods if m.startswith("ig")]
        rows = []
        ranks = self.ranks
        for t in tree_methods:
            for n in network_methods:
                a, b = self.relative[t], self.relative[n]
                constant = np.ptp(a) == 0 or np.ptp(b) == 0
                rows.append({
                    "tree": t, "network": n,
                    "spearman": float("nan") if constant else float(spearmanr(a, b)[0]),
                    "kendall": float("nan") if constant else float(kendalltau(a, b)[0]),
                    "same_top": bool(np.argmax(a) == np.argmax(b)),
                    "same_order": bool(np.array_equal(ranks[t], ranks[n])),
                })
        return rows

    def to_markdown(self, decimals: int = 3) -> str:
        """The table as the thesis prints it: ``rank (relative importance)`` per method."""
        ranks = self.ranks
        header = ["feature"] + [METHOD_LABELS.get(m, m) for m in self.methods]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for i, name in enumerate(self.feature_names):
            cells = [f"{ranks[m][i]} ({self.relative[m][i]:.{decimals}f})" for m in self.methods]
            lines.append("| " + " | ".join([name, *cells]) + " |")
        return "\n".join(lines) + "\n"

    def agreement_markdown(self) -> str:
        """The rank agreement of :meth:`rank_agreement` as a Markdown table."""
        lines = ["| tree | network | Spearman | Kendall | same top feature | same order |",
                 "|---|---|---|---|---|---|"]
        for row in self.rank_agreement():
            lines.append(f"| {METHOD_LABELS.get(row['tree'], row['tree'])} "
                         f"| {METHOD_LABELS.get(row['network'], row['network'])} "
                         f"| {row['spearman']:.2f} | {row['kendall']:.2f} "
                         f"| {'yes' if row['same_top'] else 'no'} "
                         f"| {'yes' if row['same_order'] else 'no'} |")
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict:
        """Plain lists and floats, for JSON."""
        return {
            "feature_names": list(self.feature_names),
            "relative": {m: self.relative[m].tolist() for m in self.methods},
            "ranks": {m: r.tolist() for m, r in self.ranks.items()},
            "raw": {m: v.tolist() for m, v in self.raw.items()},
            "spread": {m: v.tolist() for m, v in self.spread.items()},
            "baselines": dict(self.baselines),
            "rank_agreement": self.rank_agreement(),
        }


def feature_influence(model, X, Q, *, attributions: Mapping[str, np.ndarray] | None = None,
                      feature_names=None, n_repeats: int = 10, random_state=None,
                      n_jobs: int | None = None) -> FeatureInfluence:
    """The influence table of a fitted Q-model on states ``X`` with the oracle's ``Q``.

    Parameters
    ----------
    model : fitted regressor with one output per action
        A :class:`~sklearn_qbsp.QBSPRegressor`, :class:`~sklearn_qbsp.QBSPForestRegressor`,
        :class:`~sklearn_qbsp.DuelingQBSPRegressor`, or any regressor with
        ``feature_importances_`` (the impurity column is left out without it).
    X : array-like of shape (n_samples, n_features)
        States, e.g. held-out transitions of the oracle playing.
    Q : array-like of shape (n_samples, n_actions)
        The oracle's Q-values on ``X``.
    attributions : mapping of str to array-like of shape (n_features,), default=None
        The network's importances by method name (e.g. ``{"ig_q": ...}`` from
        :func:`sklearn_qbsp.rl.influence.integrated_gradients`), non-negative; they are
        normalised to sum to one.
    feature_names : sequence of str, default=None
        Names of the features; ``x0, x1, ...`` when omitted.
    n_repeats : int, default=10
        Permutations per feature (:func:`sklearn.inspection.permutation_importance`).
    random_state : int, RandomState instance or None, default=None
        Seeds the permutations.
    n_jobs : int or None, default=None
        Jobs of the permutation importance.

    Returns
    -------
    influence : FeatureInfluence
        Columns ``impurity`` (for a dueling model: of the advantage trees, which choose the
        action), ``permutation_fidelity`` (mean increase of the Q-value MAE when a feature is
        shuffled), ``permutation_agreement`` (mean drop of the greedy-action agreement with
        the oracle), and the given attributions.
    """
    check_is_fitted(model)
    X = check_array(X, dtype=np.float64)
    Q = check_array(Q, dtype=np.float64)
    if len(X) != len(Q):
        raise ValueError(f"X and Q have different numbers of rows: {len(X)} and {len(Q)}")
    if Q.shape[1] < 2:
        raise ValueError(f"Q must have one column per action (at least 2), got {Q.shape[1]}")
    names = _checked_names(feature_names, X.shape[1], "x{}", "feature_names", "features")
    relative, raw, spread, baselines = {}, {}, {}, {}
    importances = getattr(model, "feature_importances_", None)
    if importances is not None:
        raw["impurity"] = np.asarray(importances, dtype=np.float64)
        relative["impurity"] = _relative(raw["impurity"])
    scoring = {"fidelity": q_fidelity_score, "agreement": action_agreement_score}
    result = permutation_importance(model, X, Q, scoring=scoring, n_repeats=n_repeats,
                                    random_state=random_state, n_jobs=n_jobs)
    for key, score in scoring.items():
        method = f"permutation_{key}"
        raw[method] = result[key].importances_mean
        spread[method] = result[key].importances_std
        relative[method] = _relative(raw[method])
        baselines[method] = float(score(model, X, Q))
    for method, values in (attributions or {}).items():
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (X.shape[1],):
            raise ValueError(f"attributions[{method!r}] must have one value per feature "
                             f"({X.shape[1]}), got shape {values.shape}")
        raw[method] = values
        relative[method] = _relative(values)
    return FeatureInfluence(names, relative, raw, spread, baselines)
