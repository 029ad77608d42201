"""Integrated Gradients of a torch oracle, and the full influence table of a distilled policy.

Needs the ``explain`` extra (captum). The attributions are captum's
:class:`captum.attr.IntegratedGradients` of the oracle network.

Baseline. Integrated Gradients explains ``F(x) - F(baseline)`` along the straight path from
the baseline to ``x`` (its completeness axiom), so the baseline says what "no information"
means. The default is the mean of the states explained, so a feature's attribution is how much
its deviation from the typical visited state moves the output. Zero, the usual image baseline,
is a state only in some environments: for CartPole it is the upright equilibrium (close to the
mean of the visited states anyway), but MountainCar's position 0 lies on the right-hand slope,
far from the valley where episodes start, and would make "position" look important merely for
not being 0. ``baseline="zeros"`` and an explicit state are available.

Targets. ``"q"`` attributes the Q-value of the state's greedy action, what the table of the
thesis (*Policy Extraction via Online Q-Value Distillation*) compares; ``"gap"`` attributes
the difference between the greedy and the runner-up action's Q-values, the quantity that
decides which action is taken (the state-value part, common to every action, cancels out of
it). """

from __future__ import annotations

import numpy as np
import torch

from ..inspection import FeatureInfluence, feature_influence
from .oracle import as_oracle


def _captum():
    try:
        from captum.attr import IntegratedGradients
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("Integrated Gradients need captum; install the explain extra: "
                          "pip install 'sklearn-qbsp[explain]'", name="captum") from exc
    return IntegratedGradients


class _Gap(torch.nn.Module):
    """Q of a fixed first action minus Q of a fixed second action, per row."""

    def __init__(self, network: torch.nn.Module, first: torch.Tensor, second: torch.Tensor):
        super().__init__()
        self.network, self.first, self.second = network, first, second

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q = self.network(x)
        # captum repeats every row once per integration step, in blocks of the batch.
        reps = len(x) // len(self.first)
        first, second = self.first.repeat(reps), self.second.repeat(reps)
        rows = torch.arange(len(x))
        return q[rows, first] - q[rows, second]


def integrated_gradients(oracle, X, *, target: str = "q", baseline="mean", n_steps: int = 64,
                         batch_size: int = 2048) -> np.ndarray:
    """Integrated Gradients of the oracle network on each state.

    Parameters
    ----------
    oracle : TorchOracle, oracle name or file
        The network, read by :func:`~sklearn_qbsp.rl.oracle.as_oracle`.
    X : array-like of shape (n_samples, obs_dim)
        States to explain.
    target : {"q", "gap"}, default="q"
        Attribute the greedy action's Q-value, or its gap to the runner-up action.
    baseline : {"mean", "zeros"} or array-like of shape (obs_dim,), default="mean"
        The reference state; see the module notes for why the mean is the default.
    n_steps : int, default=64
        Riemann steps of the path integral (Gauss-Legendre, captum's default method).
    batch_size : int, default=2048
        States per captum call, to bound memory (``batch_size * n_steps`` rows at once).

    Returns
    -------
    attributions : ndarray of shape (n_samples, obs_dim)
        Per state and feature; each row sums to the target at the state minus at the
        baseline, up to the integration error.
    """
    IntegratedGradients = _captum()
    oracle = as_oracle(oracle)
    network = getattr(oracle, "network", None)
    if not isinstance(network, torch.nn.Module):
        raise TypeError("Integrated Gradients need a torch oracle (TorchOracle), "
                        f"got {type(oracle).__name__}")
    if target not in ("q", "gap"):
        raise ValueError(f"target must be 'q' or 'gap', got {target!r}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != oracle.obs_dim:
        raise ValueError(f"X must have shape (n, {oracle.obs_dim}), got {X.shape}")
    if isinstance(baseline, str):
        if baseline not in ("mean", "zeros"):
            raise ValueError(f"baseline must be 'mean', 'zeros' or a state, got {baseline!r}")
        base = X.mean(axis=0) if baseline == "mean" else np.zeros(X.shape[1])
    else:
        base = np.asarray(baseline, dtype=np.float64)
        if base.shape != (X.shape[1],):
            raise ValueError(f"baseline must have shape ({X.shape[1]},), got {base.shape}")
    param = next(network.parameters())
    out = np.empty_like(X)
    order = np.argsort(-oracle(X), axis=1)
    for start in range(0, len(X), batch_size):
        rows = slice(start, start + batch_size)
        inputs = torch.as_tensor(X[rows], dtype=param.dtype)
        base_t = torch.as_tensor(np.broadcast_to(base, inputs.shape).copy(), dtype=param.dtype)
        first = torch.as_tensor(order[rows, 0])
        if target == "q":
            ig = IntegratedGradients(network)
            attr = ig.attribute(inputs, baselines=base_t, target=first, n_steps=n_steps)
        else:
            gap = _Gap(network, first, torch.as_tensor(order[rows, 1]))
            attr = IntegratedGradients(gap).attribute(inputs, baselines=base_t, n_steps=n_steps)
        out[rows] = attr.detach().cpu().numpy()
    return out


def policy_influence(model, oracle, X, *, feature_names=None, baseline="mean",
                     n_repeats: int = 10, random_state=None, n_steps: int = 64
                     ) -> FeatureInfluence:
    """Tree and network influence side by side: the thesis' tables 4.8 and 4.9.

    Parameters
    ----------
    model : fitted Q-model
        The distilled student (one output per action).
    oracle : TorchOracle, oracle name or file
        The network it was distilled from.
    X : array-like of shape (n_samples, obs_dim)
        States, e.g. held-out transitions of the oracle playing.
    feature_names : sequence of str, default=None
        Names of the features.
    baseline : {"mean", "zeros"} or array-like, default="mean"
        Integrated Gradients' reference state (:func:`integrated_gradients`).
    n_repeats : int, default=10
        Permutations per feature.
    random_state : int, RandomState instance or None, default=None
        Seeds the permutations.
    n_steps : int, default=64
        Integration steps.

    Returns
    -------
    influence : FeatureInfluence
        :func:`~sklearn_qbsp.inspection.feature_influence` with the network columns ``ig_q``
        and ``ig_gap``: the mean absolute attribution per feature for each target.
    """
    oracle = as_oracle(oracle)
    X = np.asarray(X, dtype=np.float64)
    attributions = {
        f"ig_{target}": np.abs(integrated_gradients(oracle, X, target=target, baseline=baseline,
                                                    n_steps=n_steps)).mean(axis=0)
        for target in ("q", "gap")}
    return feature_influence(model, X, oracle(X), attributions=attributions,
                             feature_names=feature_names, n_repeats=n_repeats,
                             random_state=random_state)
