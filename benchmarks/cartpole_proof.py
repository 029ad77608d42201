"""Distil CartPole into a Q-BSP policy and verify it on the linearised dynamics with Z3.

The property is VIPER's: from every initial state in [-0.05, 0.05]^4, |theta| <= 0.1 rad at
every step up to the horizon, under x' = A x + B u (CartPole's Euler step linearised about the
upright equilibrium, u = +-10 N). For one student (seed 0) this proves horizon 10 with both
methods of bounded_safety (the affine pieces, the default, and the former SMT encoding), finds
the longest horizon proved within 60 s (the horizons 10, 20, 30, ... of one level-by-level
run), replays the first sampled violation exactly and tries inductive invariants; the ``verify``
suite measures the horizons over several seeds and against VIPER, this the other checks.

The table goes through :meth:`benchmarks._common.Context.save`, stamped like a suite's, to
``benchmarks/results/cartpole_proof.json`` and ``.md`` (or ``--out``), which
:mod:`benchmarks.publish` publishes. It takes about 15 minutes on two cores and is no suite of
``benchmarks.run`` (it has no quick size). Needs the rl and verify extras. Run from the
repository root::

    python -m benchmarks.cartpole_proof
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from sklearn_qbsp.rl import distill
from sklearn_qbsp.verify import (
    as_policy,
    bounded_safety,
    cartpole_linear,
    find_invariant,
    inductive_invariant,
    sampled_violation,
    simulate,
)
from sklearn_qbsp.verify.paths import PiecewiseSearch

from ._common import Context, markdown_table

INIT = np.array([[-0.05, 0.05]] * 4)
ANGLE, BOUND = 2, 0.1
HORIZON_LIMIT = 60.0
MAX_HORIZON = 500
SEED = 0
#: Title of the one section of ``cartpole_proof.md``.
TITLE = "Proofs on the linearised CartPole"
DESCRIPTION = (
    f"The default student of `distill(\"CartPole-v1\", iterations=6, seed={SEED})` on the "
    "linearised CartPole (`cartpole_linear()`), initial box [-0.05, 0.05]^4, |theta| <= 0.1 "
    "rad at every step."
)
NOTES = (
    "Bounded safety is decided over the closed loop's affine pieces "
    "(`sklearn_qbsp.verify.paths`): convex sets of initial states sharing an action "
    "sequence, split only where the action changes, each bounded by a certified dual "
    "bound. Their number grows exponentially with the horizon, which sets the longest "
    "horizon within the time limit; the SMT encoding (`method=\"smt\"`) decides the same "
    "question by case splits over every leaf of every step.\n\n"
    "No unbounded proof can exist when the exact rational replay confirms a sampled "
    "violation: an inductive invariant inside |theta| <= 0.1 that contains the initial box "
    "would keep every trajectory from the box safe forever, and that initial state breaks the "
    "bound at the step the replay reports (the same closed loop the verifier reads), so the "
    "template search can find none either."
)


def describe(result) -> str:
    """One cell: the status, and the violation step of a counterexample."""
    if result.status == "counterexample":
        return f"counterexample at step {result.violation_step}"
    if result.status == "unknown":
        return f"unknown ({result.reason}) after proving {result.proved_horizon} steps"
    return "proved"


def nonlinear_replay(x0: np.ndarray, model, steps: int) -> float:
    """Largest |theta| over ``steps`` steps of gymnasium's own (nonlinear) CartPole."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    env = CartPoleEnv()
    env.reset(seed=0)
    env.state = x0.astype(np.float64)
    worst = 0.0
    for _ in range(steps):
        action = int(model.predict_advantage(np.asarray(env.state)[None]).argmax())
        env.step(action)
        worst = max(worst, abs(float(env.state[ANGLE])))
    return worst


def save(ctx: Context, rows: list[tuple[str, str, str]]) -> dict[str, Path]:
    """Write the checks through :meth:`~benchmarks._common.Context.save` as ``cartpole_proof``.

    Parameters
    ----------
    ctx : Context
        The run (its stamp records Z3's version, the machine and the seed).
    rows : list of (str, str, str)
        Check, result and figures of every check, in order.

    Returns
    -------
    paths : dict of str to Path
        The JSON and Markdown files written.
    """
    cells = [[check.strip(), result, figures] for check, result, figures in rows]
    data = {"property": {"init_box": INIT.tolist(), "angle_index": ANGLE, "bound": BOUND,
                         "horizon_time_limit_s": HORIZON_LIMIT, "max_horizon": MAX_HORIZON},
            "checks": [{"check": check, "result": result, "figures": figures}
                       for check, result, figures in cells]}
    table = markdown_table(["check", "result", "figures"], cells)
    return ctx.save("cartpole_proof", data, {TITLE: f"{DESCRIPTION}\n\n{table}\n{NOTES}\n"})


def main(argv: list[str] | None = None) -> None:
    """Run every check and save the table (``--out``: the results directory)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.cartpole_proof",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="results directory (default benchmarks/results)")
    ctx = Context.make(seeds=(SEED,), out=parser.parse_args(argv).out)
    rows: list[tuple[str, str, str]] = []
    start = time.perf_counter()
    model, history = distill("CartPole-v1", iterations=6, progress=False, seed=SEED)
    best = max(history, key=lambda h: (h["mean_return"], h["agreement"]))
    leaves = model.get_n_leaves()
    assert leaves <= 45, leaves
    rows.append(("distilled student", f"{leaves} leaves ({model.advantage_.get_n_leaves()} "
                 "in the advantage tree that acts)",
                 f"{time.perf_counter() - start:.0f} s; return {best['mean_return']:.1f}, "
                 f"agreement {best['agreement']:.3f}"))
    print(rows[-1])
    A, B, forces = cartpole_linear()

    first = bounded_safety(model, A, B, forces, INIT, ANGLE, BOUND, 10, timeout=600)
    rows.append(("bounded safety, horizon 10 (pieces, the default)", describe(first),
                 f"{first.time:.2f} s"))
    print(rows[-1])
    steps = ", ".join(f"{t}: {c:.3f}" for t, c in enumerate(first.cumulative_times, 1))
    rows.append(("  cumulative time per horizon (s)", steps, "level by level"))
    rows.append(("  pieces alive per step", ", ".join(str(n) for n in first.step_pieces),
                 "convex sets of initial states with one action sequence"))
    smt = bounded_safety(model, A, B, forces, INIT, ANGLE, BOUND, 10, timeout=600,
                         method="smt")
    rows.append(("bounded safety, horizon 10 (method=\"smt\", the former default)",
                 describe(smt), f"{smt.time:.2f} s, same machine"))
    print(rows[-1])
    if first.status == "counterexample":
        worst = nonlinear_replay(first.initial_state, model, first.violation_step)
        rows.append(("  counterexample", np.array2string(first.initial_state, precision=5),
                     f"nonlinear CartPole max abs(theta) {worst:.4f}"))

    # The search for horizon h is the first h levels of any longer one: horizon h is proved
    # within the limit when the cumulative time of its first h steps is.
    long = bounded_safety(model, A, B, forces, INIT, ANGLE, BOUND, MAX_HORIZON,
                          timeout=HORIZON_LIMIT)
    cumulative = long.cumulative_times
    for horizon in range(10, long.proved_horizon + 1, 10):
        rows.append((f"bounded safety, horizon {horizon}", "proved",
                     f"{cumulative[horizon - 1]:.2f} s (cumulative); "
                     f"{long.step_pieces[horizon - 1]} pieces"))
    rows.append((f"longest horizon proved within {HORIZON_LIMIT:.0f} s", describe(long),
                 f"{long.proved_horizon} steps, {long.time:.2f} s; longest multiple of 10: "
                 f"{long.proved_horizon // 10 * 10}"))
    print(rows[-1])
    if long.status == "counterexample":
        worst = nonlinear_replay(long.initial_state, model, long.violation_step)
        rows.append(("  counterexample", np.array2string(long.initial_state, precision=5),
                     f"nonlinear CartPole max abs(theta) {worst:.4f}"))
    growth = np.array(long.step_pieces[-10:], dtype=float)
    rate = (growth[-1] / growth[0]) ** (1 / max(len(growth) - 1, 1))
    rows.append(("  growth of the pieces", f"x{rate:.3f} per step over the last 10",
                 "exponential: the cost of every exact enumeration of the action sequences"))

    step, worst, x0 = sampled_violation(model, A, B, forces, INIT, ANGLE, BOUND)
    rows.append(("sampled rollouts (100,000 initial states, 200 steps)",
                 "no violation" if step is None else f"first violation at step {step}",
                 f"max abs(theta) {worst:.4f}" + ("" if x0 is None else
                                               f"; x0 = {np.array2string(x0, precision=4)}")))
    print(rows[-1])
    if x0 is not None:
        # Exact rational replay (the policy routed exactly, A, B and the forces read as the
        # verifier reads them): a genuine violation, not a rounding artefact.
        loop = PiecewiseSearch(as_policy(model), A, B, forces, INIT[:, 0], INIT[:, 1],
                               ANGLE, BOUND)
        exact_step = loop.replay_exact(x0, 200)
        rows.append(("  exact rational replay of that initial state",
                     "no violation" if exact_step is None else
                     f"breaks the bound at step {exact_step}",
                     "so bounded safety is false from this horizon on, and no inductive "
                     "invariant containing the initial box lies inside abs(theta) <= 0.1"))
        print(rows[-1])

    box = inductive_invariant(model, A, B, forces, INIT, ANGLE, BOUND, init_box=INIT)
    rows.append(("inductive invariant: the initial box", f"{box.status} ({box.kind})",
                 f"{box.time:.2f} s"))
    print(rows[-1])
    search = find_invariant(model, A, B, forces, INIT, ANGLE, BOUND, max_iter=40, timeout=180)
    outcome = "found" if search.found else f"not found ({search.history[-1]})"
    rows.append((f"invariant search, octagon template ({search.H.shape[0]} faces)", outcome,
                 f"{search.iterations} iterations, {search.time:.0f} s"))
    print(rows[-1])
    if search.result.kind == "leaves":
        x = search.result.state
        states, _ = simulate(model, A, B, forces, x, 1)
        rows.append(("  last state that leaves", np.array2string(x, precision=4),
                     f"to {np.array2string(states[1], precision=4)}"))

    save(ctx, rows)


if __name__ == "__main__":
    main()
