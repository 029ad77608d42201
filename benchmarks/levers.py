"""Try a setting of ``distill``'s default student on development oracles only (issue 13).

A default may be chosen on development oracles and must then be reported on held-out ones
(the zoo's :data:`~benchmarks.zoo.DEVELOPMENT_SEEDS` members and the shipped oracles are the
development oracles; every other zoo member is held out). This command plays the held-out
suite's protocol on development oracles with the default student's parameters changed by
``--set``, and refuses a held-out member, so that trying a lever cannot peek at the figures it
will be judged on::

    python -m benchmarks.levers --env MountainCar-v0 --oracles shipped --seeds 10 11 12 \\
        --set rank_weight=4

Per oracle and run seed: ``distill(env_id, oracle=..., estimator=<default student with the
settings>, seed=seed)`` with the held-out suite's sizes, then the chosen iterate played on
the suites' final evaluation episodes (:func:`benchmarks.suites.gameplay.play`). Each run
appends one JSON line (settings, oracle, seed, APER, the iterates' returns, MAE and action
agreement on the held-out oracle transitions, leaves, seconds, the git commit and the
package source digest) to ``--out``; ``--set`` with nothing runs the defaults, the baseline
to compare with on the same oracles and seeds.
"""

from __future__ import annotations

import argparse
import ast
import json
import time
from pathlib import Path
from typing import Any

from . import zoo
from ._common import git_info, source_digest

#: Where the runs are appended unless ``--out`` says otherwise (git-ignored).
DEFAULT_OUT = Path(__file__).resolve().parent / "results-dev" / "levers.jsonl"
#: The oracle that ``shipped`` names: the package's own oracle of the environment.
SHIPPED = "shipped"


def parse_settings(pairs: list[str]) -> dict[str, Any]:
    """``["name=value", ...]`` as a dict, each value read as a Python literal (``4``,
    ``0.5``, ``None``, ``'auto'``) and kept as a string when it is none."""
    settings = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name:
            raise ValueError(f"--set takes name=value, got {pair!r}")
        try:
            settings[name] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            settings[name] = text
    return settings


def development_oracle(env_id: str, name: str):
    """The oracle ``name`` names (``shipped``, or a zoo member ``<width>x<depth>:<seed>``),
    loaded; a ValueError for a held-out member or a malformed name."""
    from sklearn_qbsp.rl import load_oracle

    if name == SHIPPED:
        return load_oracle(env_id)
    size, sep, seed = name.partition(":")
    width, x, depth = size.partition("x")
    if not (sep and x and width.isdigit() and depth.isdigit() and seed.isdigit()):
        raise ValueError(f"an oracle is {SHIPPED!r} or <width>x<depth>:<seed> such as "
                         f"64x2:100, got {name!r}")
    if int(seed) not in zoo.DEVELOPMENT_SEEDS:
        raise ValueError(f"zoo member {name} of {env_id} is held out: only the development "
                         f"seeds {zoo.DEVELOPMENT_SEEDS} and the shipped oracle may be used "
                         "to choose settings")
    path = zoo.member_path(env_id, (int(width),) * int(depth), int(seed))
    if not path.is_file():
        raise ValueError(f"zoo member {name} of {env_id} is not trained ({path} is missing; "
                         f"python -m benchmarks.zoo --envs {env_id})")
    return load_oracle(path)


def run_one(env_id: str, oracle_name: str, seed: int, settings: dict[str, Any],
            size: dict[str, Any]) -> dict[str, Any]:
    """One distillation with the changed default student, played as the suites play it."""
    from sklearn_qbsp.rl import distill
    from sklearn_qbsp.rl.distillation import default_student
    from sklearn_qbsp.rl.envs import make_env

    from .suites.gameplay import play

    oracle = development_oracle(env_id, oracle_name)
    n_actions = int(make_env(env_id).action_space.n)
    student = default_student(n_actions, seed, size["iterations"] * size["batch"])
    student.set_params(**settings)
    start = time.perf_counter()
    student, history = distill(env_id, oracle=oracle, estimator=student,
                               iterations=size["iterations"], batch_size=size["batch"],
                               test_size=size["test_size"],
                               eval_episodes=size["select_episodes"], seed=seed,
                               progress=False)
    seconds = time.perf_counter() - start
    aper = play(env_id, student, size, seed)
    return {"env": env_id, "oracle": oracle_name, "seed": seed, "settings": settings,
            "mean": aper["mean"], "std": aper["std"], "leaves": int(student.get_n_leaves()),
            "iterate_returns": [record["mean_return"] for record in history],
            "iterate_mae": [record["mae"] for record in history],
            "iterate_agreement": [record["agreement"] for record in history],
            "distill_seconds": seconds, "git": git_info(), "source_sha256": source_digest()}


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: every oracle x seed, one JSON line each."""
    from .suites import heldout

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, choices=zoo.ENVS)
    parser.add_argument("--oracles", nargs="+", default=[SHIPPED],
                        help=f"{SHIPPED!r} or development zoo members <width>x<depth>:<seed>")
    parser.add_argument("--seeds", nargs="+", type=int, default=[10, 11, 12],
                        help="run seeds (the suites report seeds 0-2; use others here)")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                        help="parameters of the default student to change")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    settings = parse_settings(args.set)
    for name in args.oracles:  # every oracle is checked before the first run
        development_oracle(args.env, name)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.oracles:
        for seed in args.seeds:
            result = run_one(args.env, name, seed, settings, heldout.FULL)
            with args.out.open("a") as fh:
                fh.write(json.dumps(result) + "\n")
            print(f"{args.env} {name} seed {seed} {settings}: {result['mean']:.2f} "
                  f"+- {result['std']:.2f} ({result['leaves']} leaves, "
                  f"{result['distill_seconds']:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
