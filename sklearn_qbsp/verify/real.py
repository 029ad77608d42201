"""A sound enclosure of gymnasium's real CartPole step, and its replay in the environment.

A proof about a linear model says nothing about the environment unless the model's error is
bounded. Here the real Euler step ``f`` of gymnasium's ``CartPoleEnv`` (``sin``, ``cos``,
``theta_dot**2`` and the coupled accelerations, constants read from the env object) is
enclosed, on every box of states, by an affine map plus a remainder interval:
``f(x, F) - (A x + B F)`` lies in ``[low, high]`` for every ``x`` of the box
(:class:`CartPoleRemainder`). :func:`~sklearn_qbsp.verify.bounded_safety` with
``dynamics="cartpole"`` carries that remainder along its affine pieces, so its proofs are
statements about ``CartPoleEnv.step``; its counterexamples are replayed in the environment
(:func:`cartpole_rollout`).

How the bounds are made rigorous
--------------------------------
The remainder is evaluated without cancellation: ``sin(theta) = theta S`` and
``cos(theta) = 1 - theta**2 C`` with ``S`` in ``[1 - theta**2 / 6, 1]`` and ``C`` in
``[1/2 - theta**2 / 24, 1/2]`` (true for every ``theta``), so every term of the remainder is an
explicit product of small intervals and the linear part never appears twice. Every interval
operation is rounded outwards by one ulp (:func:`numpy.nextafter`), which covers the
round-to-nearest error of the operation. The environment computes in float64, and its own
rounding (and that of ``numpy.sin`` and ``numpy.cos``) is covered by a final outward pad of
``_PAD`` (1e-9) times the magnitude of the terms, about 10^6 times the few ulps it can be.

The policy acts on the observation, the float32 rounding of the state: every cut is tested
with a slack of ``2**-24`` times the magnitudes of the state, the largest relative error of
that rounding.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from .policy import policy_greedy_actions

#: Relative outward pad covering the environment's own float64 rounding.
_PAD = 1e-9
#: Largest relative error of rounding a float64 to float32 (the observation).
OBS_ROUNDING = 2.0 ** -24


def _down(a):
    return np.nextafter(a, -np.inf)


def _up(a):
    return np.nextafter(a, np.inf)


def _add(a, b):
    return _down(a[0] + b[0]), _up(a[1] + b[1])


def _sub(a, b):
    return _down(a[0] - b[1]), _up(a[1] - b[0])


def _mul(a, b):
    p = (a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1])
    return _down(np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))), \
        _up(np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3])))


def _scale(c: float, a):
    lo, hi = (c * a[0], c * a[1]) if c >= 0 else (c * a[1], c * a[0])
    return _down(lo), _up(hi)


def _square(a):
    lo = np.where((a[0] <= 0) & (a[1] >= 0), 0.0, np.minimum(a[0] * a[0], a[1] * a[1]))
    return _down(lo), _up(np.maximum(a[0] * a[0], a[1] * a[1]))


def _recip_positive(a):
    """``1 / a`` for an interval of positive numbers."""
    if np.any(a[0] <= 0):
        raise ArithmeticError("the interval must be positive")
    return _down(1.0 / a[1]), _up(1.0 / a[0])


def _const(c: float, like):
    return np.full_like(like, c), np.full_like(like, c)


def _mag(a):
    return np.maximum(np.abs(a[0]), np.abs(a[1]))


def _cartpole_env(env):
    if env is None:
        from gymnasium.envs.classic_control.cartpole import CartPoleEnv

        env = CartPoleEnv()
    env = getattr(env, "unwrapped", env)
    for name in ("tau", "gravity", "length", "masspole", "masscart", "force_mag"):
        if not hasattr(env, name):
            raise TypeError(f"env must be a gymnasium CartPoleEnv, got {type(env).__name__}")
    if getattr(env, "kinematics_integrator", "euler") != "euler":
        raise ValueError("the real CartPole dynamics are enclosed for the Euler integrator "
                         "only")
    return env


class CartPoleRemainder:
    """Rigorous bounds of ``f(x, F) - (A x + B F)`` on boxes, ``f`` CartPole's real step.

    ``f`` is :meth:`CartPoleEnv.step`'s Euler update with the env's constants (``tau``,
    ``gravity``, ``length``, ``masspole``, ``masscart``, ``force_mag``). ``A`` and ``B`` are any
    affine part; the remainder is smallest for :func:`~sklearn_qbsp.verify.cartpole_linear`'s,
    about which it is written (see the module docstring for why the bounds are rigorous).

    Parameters
    ----------
    A : ndarray of shape (4, 4)
        The affine part's state matrix.
    B : ndarray of shape (4,)
        Its input vector.
    env : gymnasium CartPoleEnv or None, default=None
        Where to read the constants; None uses a default ``CartPoleEnv()``.

    Attributes
    ----------
    forces : ndarray of shape (2,)
        The force of each action, ``-force_mag`` and ``+force_mag``, as the env applies it.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, env=None):
        from .dynamics import cartpole_linear

        env = _cartpole_env(env)
        self.env = env
        self.tau, self.g = float(env.tau), float(env.gravity)
        self.l, self.m = float(env.length), float(env.masspole)
        M = float(env.masscart) + self.m
        self.M = M
        self.forces = np.array([-float(env.force_mag), float(env.force_mag)])
        A_lin, B_lin, _ = cartpole_linear(env)
        # The remainder below is written about the exact linearisation; the affine part's
        # difference from cartpole_linear's floats (zero for its own A, B) is an interval
        # term, and those floats' distance from the exact values (a few ulps) is in the pad.
        self.dA = A_lin - np.asarray(A, dtype=np.float64)
        self.dB = B_lin - np.asarray(B, dtype=np.float64).reshape(-1)
        self._absA, self._absB = np.abs(A_lin), np.abs(B_lin)
        # D = l (4/3 - m / M) and the other constants as tight intervals of their exact values.
        f = Fraction
        l, m, MM = (f(v) for v in (self.l, self.m, M))
        D = l * (f(4, 3) - m / MM)

        def iv(q: Fraction):
            x = float(q)
            return (float(_down(x)), float(_up(x)))

        self._D = iv(D)
        self._pml_M = iv(m * l / MM)
        self._invM = iv(1 / MM)

    def bounds(self, lo: np.ndarray, hi: np.ndarray, force: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of ``f(x, F) - (A x + B F)`` over the boxes ``[lo, hi]``.

        Parameters
        ----------
        lo, hi : ndarray of shape (n, 4)
            Boxes of states ``(x, x_dot, theta, theta_dot)``, one per row.
        force : ndarray of shape (n,)
            The force ``F`` applied in each box (one of :attr:`forces`).

        Returns
        -------
        low, high : ndarray of shape (n, 4)
            For every state ``x`` of box ``i``, the environment's next state minus
            ``A x + B F_i`` lies in ``[low[i], high[i]]``.
        """
        lo = np.atleast_2d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_2d(np.asarray(hi, dtype=np.float64))
        F = np.asarray(force, dtype=np.float64).reshape(-1)
        th = (lo[:, 2], hi[:, 2])
        thd = (lo[:, 3], hi[:, 3])
        th2 = _square(th)
        one = _const(1.0, th[0])
        S = _sub(one, _scale(1 / 6, th2))
        S = (S[0], np.ones_like(S[1]))  # sin(t)/t in [1 - t^2/6, 1]
        C = _sub(_const(0.5, th[0]), _scale(1 / 24, th2))
        C = (C[0], np.full_like(C[1], 0.5))  # (1 - cos t)/t^2 in [1/2 - t^2/24, 1/2]
        th2C = _mul(th2, C)  # 1 - cos(theta)
        thS = _mul(th, S)  # sin(theta)
        Fi = (F, F)
        # temp = (F + m l thd^2 sin) / M = F / M + (m l / M) thd^2 theta S
        centrifugal = _mul(self._pml_M, _mul(_square(thd), thS))
        temp = _add(_mul(Fi, self._invM), centrifugal)
        # theta_acc = N / (D + E): N = g theta S - (1 - theta^2 C) temp, E the denominator's
        # excess l m / M (1 - cos^2) = (l m / M) theta^2 C (2 - theta^2 C) >= 0.
        N_lin = _sub(_scale(self.g, th), _mul(Fi, self._invM))
        dN = _add(_sub(_scale(self.g, _mul(th, _sub(S, one))), centrifugal),
                  _mul(th2C, temp))
        E = _mul(self._pml_M, _mul(th2C, _sub(_const(2.0, th[0]), th2C)))
        E = (np.maximum(E[0], 0.0), E[1])
        den = _add(self._D, E)
        inv_den = _recip_positive(den)
        inv_D = _recip_positive(self._D)
        # theta_acc - theta_acc_lin = dN / (D + E) - N_lin E / (D (D + E))
        d_thacc = _sub(_mul(dN, inv_den), _mul(_mul(N_lin, E), _mul(inv_D, inv_den)))
        thacc = _add(_mul(N_lin, inv_D), d_thacc)
        # x_acc - x_acc_lin = (m l / M) (thd^2 theta S - d_thacc + theta_acc theta^2 C)
        d_xacc = _mul(self._pml_M, _add(_sub(_mul(_square(thd), thS), d_thacc),
                                        _mul(thacc, th2C)))
        zero = np.zeros_like(th[0])
        d_lo = np.column_stack([zero, _scale(self.tau, d_xacc)[0], zero,
                                _scale(self.tau, d_thacc)[0]])
        d_hi = np.column_stack([zero, _scale(self.tau, d_xacc)[1], zero,
                                _scale(self.tau, d_thacc)[1]])
        # The affine part's difference from the exact linearisation, over the box.
        center, radius = (lo + hi) / 2, (hi - lo) / 2
        corr_c = center @ self.dA.T + np.outer(F, self.dB)
        corr_r = radius @ np.abs(self.dA).T
        xmag = np.maximum(np.abs(lo), np.abs(hi))
        # Pad: the env's float64 rounding, the few ulps of cartpole_linear's floats and the
        # rounding of the correction, relative to the magnitudes of the step's terms.
        acc_mag = np.column_stack([zero, _mag(temp) + self._pml_M[1] * _mag(thacc), zero,
                                   _mag(thacc)])
        mag = (xmag + self.tau * acc_mag + xmag @ (self._absA + np.abs(self.dA)).T
               + np.outer(np.abs(F), self._absB + np.abs(self.dB)))
        pad = _PAD * (mag + 1e-12)
        return d_lo + corr_c - corr_r - pad, d_hi + corr_c + corr_r + pad

    def rollout(self, policy, x0, horizon: int) -> np.ndarray:
        """The states of :func:`cartpole_rollout` in this remainder's environment."""
        return cartpole_rollout(policy, x0, horizon, self.env)[0]


def cartpole_rollout(policy, x0, horizon: int, env=None) -> tuple[np.ndarray, np.ndarray]:
    """Replay the closed loop in gymnasium's CartPole: the policy acts on the observations.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        Acts through :func:`~sklearn_qbsp.verify.policy_greedy_actions` on the float32
        observation of each state.
    x0 : array-like of shape (4,)
        Initial state, set as the environment's state.
    horizon : int
        Steps to take.
    env : gymnasium CartPoleEnv or None, default=None
        The environment; None makes a default ``CartPoleEnv()``.

    Returns
    -------
    states : ndarray of shape (horizon + 1, 4)
        The environment's float64 states ``x_0, ..., x_horizon``.
    actions : ndarray of shape (horizon,)
    """
    env = _cartpole_env(env)
    env.reset(seed=0)
    env.state = np.array(x0, dtype=np.float64)
    states = [env.state.copy()]
    actions = []
    for _ in range(horizon):
        obs = np.asarray(env.state, dtype=np.float32).astype(np.float64)
        a = int(policy_greedy_actions(policy, obs[None])[0])
        actions.append(a)
        # Stepping on past the env's own termination only logs a warning; the state still
        # follows the same Euler update, which is what the property is about.
        env.steps_beyond_terminated = None
        env.step(a)
        states.append(np.array(env.state, dtype=np.float64))
    return np.array(states), np.array(actions, dtype=np.int64)


def _cartpole_steps(env, X: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """:meth:`CartPoleEnv.step`'s Euler update on every row of ``X`` at once, written with the
    env's operations in its order, so that a row follows the env's own trajectory."""
    x, x_dot, theta, theta_dot = X.T
    force = np.where(actions == 1, env.force_mag, -env.force_mag)
    costheta, sintheta = np.cos(theta), np.sin(theta)
    temp = (force + env.polemass_length * np.square(theta_dot) * sintheta) / env.total_mass
    thetaacc = (env.gravity * sintheta - costheta * temp) / (
        env.length * (4.0 / 3.0 - env.masspole * np.square(costheta) / env.total_mass))
    xacc = temp - env.polemass_length * thetaacc * costheta / env.total_mass
    return np.column_stack((x + env.tau * x_dot, x_dot + env.tau * xacc,
                            theta + env.tau * theta_dot, theta_dot + env.tau * thetaacc))


def cartpole_falsify(policy, horizon: int, *, bound: float = 0.1, init: float = 0.05,
                     n_samples: int = 5000, seed: int = 0, env=None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Initial states from which the policy breaks CartPole's property in gymnasium, found by
    rollouts from uniformly sampled ones.

    All samples of ``[-init, init]^4`` step in lockstep through the env's own Euler update,
    the policy acting on their float32 observations; every start whose pole angle leaves
    ``[-bound, bound]`` within ``horizon`` steps is replayed in the environment itself
    (every start's own :func:`cartpole_rollout`, the starts in lockstep so that they share
    the policy's calls) and kept only if the replay breaks the bound too. A quick way
    to refute a property, or to find where a policy fails long after the horizon a proof
    reaches; it proves nothing when it finds nothing.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        The controller.
    horizon : int
        Steps simulated.
    bound : float, default=0.1
        The pole-angle bound, in radians.
    init : float, default=0.05
        Half-width of the initial box.
    n_samples : int, default=5000
        Initial states drawn.
    seed : int, default=0
        Seeds the draw.
    env : gymnasium CartPoleEnv or None, default=None
        Where to read the constants and replay; None makes a default ``CartPoleEnv()``.

    Returns
    -------
    initial_states : ndarray of shape (n_violations, 4)
        The confirmed starts, earliest violation first (ties in the order drawn).
    violation_steps : ndarray of shape (n_violations,)
        The first step at which each breaks the bound.
    """
    for name, value in (("horizon", horizon), ("n_samples", n_samples)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    for name, value in (("bound", bound), ("init", init)):
        if not (isinstance(value, int | float | np.number) and np.isfinite(value)
                and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    env = _cartpole_env(env)
    X0 = np.random.default_rng(seed).uniform(-init, init, size=(int(n_samples), 4))
    X = X0.copy()
    first = np.zeros(len(X0), dtype=np.int64)  # 0: not broken yet
    for t in range(1, int(horizon) + 1):
        actions = policy_greedy_actions(policy, X.astype(np.float32).astype(np.float64))
        X = _cartpole_steps(env, X, actions)
        first[(first == 0) & (np.abs(X[:, 2]) > bound)] = t
    order = np.flatnonzero(first)
    order = order[np.argsort(first[order], kind="stable")]
    replayed = _cartpole_replays(policy, X0[order], first[order], env)
    keep = order[np.abs(replayed[:, 2]) > bound]
    return X0[keep], first[keep]


def _cartpole_replays(policy, X0, steps, env=None) -> np.ndarray:
    """The state at step ``steps[i]`` of :func:`cartpole_rollout` from every ``X0[i]``.

    The rows are replayed in lockstep: one policy call per step on every row still going,
    then each row is stepped by the environment's own ``step`` (its state set to the row's).
    A row's states are therefore those of its own :func:`cartpole_rollout`; only the policy
    calls, which cost the most, are shared (sampled violations number in the hundreds).

    Parameters
    ----------
    policy : TreePolicy or fitted model
    X0 : array-like of shape (n, 4)
        Initial states.
    steps : array-like of int, shape (n,)
        Steps to replay each row (>= 0).
    env : gymnasium CartPoleEnv or None, default=None

    Returns
    -------
    states : ndarray of shape (n, 4)
        Row ``i``'s float64 state after ``steps[i]`` steps.
    """
    env = _cartpole_env(env)
    env.reset(seed=0)
    X = np.array(X0, dtype=np.float64).reshape(-1, 4)
    steps = np.asarray(steps, dtype=np.int64)
    for t in range(int(steps.max(initial=0))):
        live = np.flatnonzero(steps > t)
        obs = X[live].astype(np.float32).astype(np.float64)
        for i, a in zip(live, policy_greedy_actions(policy, obs), strict=True):
            env.state = X[i].copy()
            env.steps_beyond_terminated = None  # as in cartpole_rollout: past termination
            env.step(int(a))
            X[i] = env.state
    return X
