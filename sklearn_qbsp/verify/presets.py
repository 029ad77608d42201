"""The property and dynamics verified for each environment's students (``qbsp verify``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Preset:
    """How a student of one environment is verified.

    Attributes
    ----------
    env_id : str
        The gymnasium id.
    n_features, n_actions : int
        The shape of the environment's students.
    dynamics : tuple of str
        The dynamics the property can be checked on, the real environment's first (the
        default).
    horizon : int
        The default horizon.
    describe : callable
        ``describe(horizon, dynamics, **options) -> str``: the property in one line.
    run : callable
        ``run(policy, horizon, dynamics, timeout, method=None, **options)``: a
        :class:`~sklearn_qbsp.verify.SafetyResult` or
        :class:`~sklearn_qbsp.verify.reach.ReachResult` (both have ``status``, ``time`` and
        ``dynamics``); ``method`` one of :attr:`methods`, None for the first.
    falsify : callable or None, default=None
        ``falsify(policy, horizon, n_samples, seed, **options)``: the initial states (n, d)
        from which sampled rollouts in the real environment break the property within
        ``horizon`` steps, earliest first, and those steps (n,); None where the preset has
        no sampler.
    methods : tuple of str, default=()
        The proof methods ``run`` can use, the default first; empty where there is one
        method only.
    """

    env_id: str
    n_features: int
    n_actions: int
    dynamics: tuple[str, ...]
    horizon: int
    describe: Callable[..., str]
    run: Callable
    falsify: Callable | None = None
    methods: tuple[str, ...] = ()

    def check_method(self, method: str | None, name: str = "method") -> str | None:
        """The method ``run`` proves by for ``method`` (None: the default, or None where
        there is one method); a ValueError that names ``name`` (the caller's argument) if
        the preset has no such method."""
        if method is None:
            return self.methods[0] if self.methods else None
        if method not in self.methods:
            raise ValueError(f"{name} of {self.env_id} must be one of {self.methods}, got "
                             f"{method!r}" if self.methods else
                             f"{self.env_id} has one proof method; {name} must be None, got "
                             f"{method!r}")
        return method


def _check_dynamics(preset: str, dynamics: str, allowed: tuple[str, ...]) -> None:
    if dynamics not in allowed:
        raise ValueError(f"{preset} is verified on dynamics {' or '.join(map(repr, allowed))}"
                         f", got {dynamics!r}")


def _cartpole_describe(horizon: int, dynamics: str, *, bound: float = 0.1,
                       init: float = 0.05) -> str:
    where = ("gymnasium's real CartPole step" if dynamics == "cartpole"
             else "the Euler step linearised about the upright equilibrium")
    return (f"|pole_angle| <= {bound} for {horizon} steps from [-{init}, {init}]^4 on "
            f"{where}")


def _cartpole_run(policy, horizon: int, dynamics: str = "cartpole", timeout: float = 600.0,
                  method: str | None = None, *, bound: float = 0.1, init: float = 0.05):
    """VIPER's CartPole property: the pole angle stays within ``bound`` rad from every state
    of ``[-init, init]^4``, by :func:`~sklearn_qbsp.verify.bounded_safety`'s ``"pieces"``
    (the default) or ``"chained"`` search."""
    # Looked up at call time, so that a patched bounded_safety (the CLI's tests) is used.
    from . import bounded_safety, cartpole_linear

    _check_dynamics("CartPole-v1", dynamics, ("cartpole", "linear"))
    method = PRESETS["CartPole-v1"].check_method(method)
    A, B, forces = cartpole_linear()
    box = np.array([[-init, init]] * 4)
    return bounded_safety(policy, A, B, forces, box, 2, bound, horizon, timeout=timeout,
                          dynamics=dynamics, method=method)


def _cartpole_falsify(policy, horizon: int, n_samples: int, seed: int, *, bound: float = 0.1,
                      init: float = 0.05):
    """Sampled violations of :func:`_cartpole_run`'s property on gymnasium's real step."""
    from .real import cartpole_falsify

    return cartpole_falsify(policy, horizon, bound=bound, init=init, n_samples=n_samples,
                            seed=seed)


def _mountain_car_describe(horizon: int, dynamics: str) -> str:
    return (f"the goal (position >= 0.5) within {horizon} steps from every position in "
            "[-0.6, -0.4] at velocity 0, on gymnasium's real MountainCar step")


def _mountain_car_run(policy, horizon: int, dynamics: str = "mountaincar",
                      timeout: float = 600.0, method: str | None = None):
    """Mountain Car's reach property from gymnasium's reset range."""
    from .reach import mountain_car_reach

    _check_dynamics("MountainCar-v0", dynamics, ("mountaincar",))
    PRESETS["MountainCar-v0"].check_method(method)
    return mountain_car_reach(policy, horizon, timeout=timeout)


#: CartPole's proof methods (:func:`~sklearn_qbsp.verify.bounded_safety`): the plain
#: piecewise search, exact on the linear loop and the default, then the chained one, which
#: reaches further but leaves undecided what a hull of a later segment cannot prove.
_CARTPOLE_METHODS = ("pieces", "chained")

#: The verification preset of every environment ``qbsp verify`` knows, by gymnasium id.
PRESETS: dict[str, Preset] = {
    "CartPole-v1": Preset("CartPole-v1", 4, 2, ("cartpole", "linear"), 10,
                          _cartpole_describe, _cartpole_run, _cartpole_falsify,
                          _CARTPOLE_METHODS),
    "MountainCar-v0": Preset("MountainCar-v0", 2, 3, ("mountaincar",), 200,
                             _mountain_car_describe, _mountain_car_run),
}
