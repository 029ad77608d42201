"""Linear closed-loop dynamics ``x' = A x + B u``: the CartPole preset, replay, and sound
interval bounds of the reachable states."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from .policy import policy_greedy_actions

#: Relative padding of float interval bounds, far above their rounding error.
_PAD = 1e-9


def cartpole_linear(env=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CartPole's Euler step linearised about the upright equilibrium.

    With total mass ``M = masscart + masspole``, ``m = masspole``, half-length ``l``, gravity
    ``g`` and ``D = l (4/3 - m / M)``, gymnasium's step at ``sin(theta) = theta``,
    ``cos(theta) = 1`` and ``theta_dot^2 = 0`` has accelerations
    ``theta_acc = (g theta - F / M) / D`` and ``x_acc = F / M - m l theta_acc / M``; the Euler
    update of ``(x, x_dot, theta, theta_dot)`` with step ``tau`` is then linear in the state
    and in the force ``F``.

    Parameters
    ----------
    env : gymnasium CartPoleEnv or None, default=None
        Where to read ``tau``, ``force_mag``, ``masscart``, ``masspole``, ``length`` and
        ``gravity``; None uses a default
        :class:`gymnasium.envs.classic_control.cartpole.CartPoleEnv`.

    Returns
    -------
    A : ndarray of shape (4, 4)
        State matrix.
    B : ndarray of shape (4,)
        Input vector (per newton of force).
    action_forces : ndarray of shape (2,)
        The force of each action: ``-force_mag`` for action 0, ``+force_mag`` for action 1.
    """
    if env is None:
        from gymnasium.envs.classic_control.cartpole import CartPoleEnv

        env = CartPoleEnv()
    env = getattr(env, "unwrapped", env)
    if getattr(env, "kinematics_integrator", "euler") != "euler":
        raise ValueError("cartpole_linear linearises the Euler integrator only")
    # The constants read as the decimals they are written as, the formulas evaluated exactly:
    # each entry is then the float nearest the exact linearisation.
    tau, g, l, m, mc = (Fraction(repr(float(v))) for v in
                        (env.tau, env.gravity, env.length, env.masspole, env.masscart))
    M = mc + m
    D = l * (Fraction(4, 3) - m / M)
    A = np.eye(4)
    A[0, 1] = A[2, 3] = float(tau)
    A[1, 2] = float(-tau * m * l * g / (M * D))
    A[3, 2] = float(tau * g / D)
    B = np.array([0.0, float(tau * (1 / M + m * l / (M * M * D))), 0.0, float(-tau / (M * D))])
    return A, B, np.array([-env.force_mag, env.force_mag], dtype=np.float64)


def simulate(policy, A, B, action_forces, x0, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Replay the closed loop ``x_{t+1} = A x_t + B * action_forces[pi(x_t)]`` in floats.

    Parameters
    ----------
    policy : TreePolicy or fitted regressor
        Acts through :func:`~sklearn_qbsp.verify.policy_greedy_actions`, that is through the model's
        own ``predict``.
    A : array-like of shape (n_features, n_features)
    B : array-like of shape (n_features,)
    action_forces : array-like of shape (n_actions,)
    x0 : array-like of shape (n_features,)
        Initial state.
    horizon : int
        Steps to take.

    Returns
    -------
    states : ndarray of shape (horizon + 1, n_features)
        ``x_0, ..., x_horizon``.
    actions : ndarray of shape (horizon,)
        The action taken at each of ``x_0, ..., x_{horizon-1}``.
    """
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    forces = np.asarray(action_forces, dtype=np.float64)
    states = [np.asarray(x0, dtype=np.float64)]
    actions = []
    for _ in range(horizon):
        a = int(policy_greedy_actions(policy, states[-1][None])[0])
        actions.append(a)
        states.append(A @ states[-1] + B * forces[a])
    return np.array(states), np.array(actions, dtype=np.int64)


def sampled_violation(policy, A, B, action_forces, init_box, angle_index: int, bound: float,
                      *, n_samples: int = 100_000, steps: int = 200, seed: int = 0
                      ) -> tuple[int | None, float, np.ndarray | None]:
    """Search a violation by simulation: the closed loop from uniformly sampled initial states.

    A quick falsifier beside :func:`~sklearn_qbsp.verify.bounded_safety`: all samples step in
    lockstep through ``x_{t+1} = A x_t + B * action_forces[pi(x_t)]``, the policy acting by
    :func:`~sklearn_qbsp.verify.policy_greedy_actions`.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        The controller.
    A, B, action_forces
        The dynamics, as in :func:`simulate`.
    init_box : array-like of shape (n_features, 2)
        ``[low, high]`` of every coordinate of the initial states.
    angle_index : int
        The bounded coordinate.
    bound : float
        The safe range is ``[-bound, bound]``.
    n_samples : int, default=100_000
        Initial states drawn.
    steps : int, default=200
        Steps simulated at most.
    seed : int, default=0
        Seeds the draw.

    Returns
    -------
    step : int or None
        The first step at which some sample leaves the safe range (None if none does).
    worst : float
        The largest ``|x[angle_index]|`` seen up to that step.
    initial_state : ndarray of shape (n_features,) or None
        A sample that leaves at ``step``.
    """
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    forces = np.asarray(action_forces, dtype=np.float64)
    box = np.asarray(init_box, dtype=np.float64)
    X0 = np.random.default_rng(seed).uniform(box[:, 0], box[:, 1], size=(n_samples, len(box)))
    X, worst = X0.copy(), 0.0
    for step in range(1, steps + 1):
        X = X @ A.T + np.outer(forces[policy_greedy_actions(policy, X)], B)
        angle = np.abs(X[:, angle_index])
        worst = max(worst, float(angle.max()))
        broken = np.flatnonzero(angle > bound)
        if broken.size:
            return step, worst, X0[broken[0]]
    return None, worst, None


class ReachBounds:
    """Sound boxes around the states reachable from a box, one step at a time.

    Step ``t`` is bounded twice, and the bounds intersected: by the exact box hull of
    ``A^t X_0 + sum_s A^{t-1-s} B u_s`` with each ``u_s`` in the interval of the forces still
    possible at step ``s`` (no wrapping effect), and by interval arithmetic on the previous
    box, which may have been narrowed (for instance to a proved safe range). Float bounds are
    padded outwards by far more than their rounding error.

    Parameters
    ----------
    A : ndarray of shape (n_features, n_features)
    B : ndarray of shape (n_features,)
    lo, hi : ndarray of shape (n_features,)
        The initial box.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.A, self.B = A, B
        self.lo, self.hi = lo.astype(np.float64), hi.astype(np.float64)
        self._center, self._radius = (lo + hi) / 2, (hi - lo) / 2
        self._M = np.eye(A.shape[0])
        self._inputs: list[tuple[np.ndarray, float, float]] = []

    def step(self, u_min: float, u_max: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance one step with the input in ``[u_min, u_max]``; returns the new box."""
        A, B = self.A, self.B
        self._M = A @ self._M
        self._inputs = [(A @ G, a, b) for G, a, b in self._inputs] + [(B.copy(), u_min, u_max)]
        center = self._M @ self._center
        radius = np.abs(self._M) @ self._radius
        mag = np.abs(self._M) @ (np.abs(self._center) + self._radius)
        for G, a, b in self._inputs:
            center = center + G * (a + b) / 2
            radius = radius + np.abs(G) * (b - a) / 2
            mag = mag + np.abs(G) * max(abs(a), abs(b))
        pad = _PAD * (mag + 1e-3)
        lo_hull, hi_hull = center - radius - pad, center + radius + pad
        c, r = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        mid = A @ c + B * (u_min + u_max) / 2
        half = np.abs(A) @ r + np.abs(B) * (u_max - u_min) / 2
        pad = _PAD * (np.abs(A) @ np.maximum(np.abs(self.lo), np.abs(self.hi))
                      + np.abs(B) * max(abs(u_min), abs(u_max)) + 1e-3)
        self.lo = np.maximum(lo_hull, mid - half - pad)
        self.hi = np.minimum(hi_hull, mid + half + pad)
        return self.lo, self.hi

    def narrow(self, index: int, low: float, high: float) -> None:
        """Intersect the current box's coordinate ``index`` with ``[low, high]``."""
        self.lo[index] = max(self.lo[index], low)
        self.hi[index] = min(self.hi[index], high)
