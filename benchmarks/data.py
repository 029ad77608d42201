"""The thesis' fidelity data: consecutive transitions of the shipped oracle playing.

:func:`transitions` plays the shipped DQN oracle of an environment with
:class:`sklearn_qbsp.rl.rollouts.RolloutStream` (the oracle acts at every step, episodes are
seeded ``seed, seed + 1, ...``), labels every visited state with the oracle's Q-values, and
cuts the stream into the first ``n_train`` transitions for training and the next ``n_test``
for testing. The arrays are cached in ``benchmarks/.cache/`` keyed by the environment, the
seed, the sizes and a digest of the oracle file, so every suite and every peer sees the same
transitions and a second run does not replay them.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

#: Where the transitions are cached (``BENCH_CACHE`` overrides it).
CACHE_DIR = Path(os.environ.get("BENCH_CACHE", Path(__file__).resolve().parent / ".cache"))
#: The environments of the thesis' chapter 4 with a shipped oracle.
ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")
#: Chunk of the stream drawn per call to ``RolloutStream.batch`` (does not change the data).
_CHUNK = 5000


@dataclass
class Transitions:
    """Training and test transitions of one environment and seed."""

    env_id: str
    seed: int
    S_train: np.ndarray
    Q_train: np.ndarray
    S_test: np.ndarray
    Q_test: np.ndarray

    @property
    def n_actions(self) -> int:
        return int(self.Q_train.shape[1])

    def __iter__(self):
        """Unpacks as ``S_train, Q_train, S_test, Q_test``."""
        return iter((self.S_train, self.Q_train, self.S_test, self.Q_test))


def oracle_digest(env_id: str) -> str:
    """First 12 hex digits of the SHA-256 of the shipped oracle file of ``env_id``."""
    path = resources.files("sklearn_qbsp.rl") / "pretrained" / f"{env_id}.pt"
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def cache_path(env_id: str, seed: int, n_train: int, n_test: int) -> Path:
    """The cache file of one call of :func:`transitions`."""
    return CACHE_DIR / (f"transitions_{env_id}_s{seed}_{n_train}_{n_test}_"
                        f"{oracle_digest(env_id)}.npz")


def transitions(env_id: str, seed: int, n_train: int = 30_000, n_test: int = 10_000, *,
                cache: bool = True) -> Transitions:
    """Consecutive transitions of the shipped oracle of ``env_id`` playing.

    Parameters
    ----------
    env_id : str
        One of :data:`ENVS`.
    seed : int
        Seeds the rollout stream (episode ``k`` starts from ``reset(seed=seed + k)``).
    n_train, n_test : int
        The first ``n_train`` transitions train, the next ``n_test`` test.
    cache : bool, default=True
        Read and write ``benchmarks/.cache/``.

    Returns
    -------
    data : Transitions
        Unpacks as ``S_train, Q_train, S_test, Q_test``: states (n, d) and the oracle's
        Q-values (n, n_actions), float64.
    """
    path = cache_path(env_id, seed, n_train, n_test)
    if cache and path.is_file():
        with np.load(path) as z:
            return Transitions(env_id, seed, z["S_train"], z["Q_train"], z["S_test"],
                               z["Q_test"])
    from sklearn_qbsp.rl.oracle import load_oracle
    from sklearn_qbsp.rl.rollouts import RolloutStream

    # One environment: the transitions are consecutive, episode after episode, so the test
    # set is the stretch of play after the training one (copies would interleave episodes).
    stream = RolloutStream(env_id, load_oracle(env_id), seed=seed, n_envs=1)
    total, S, Q = n_train + n_test, [], []
    while sum(len(s) for s in S) < total:
        b = stream.batch(min(_CHUNK, total - sum(len(s) for s in S)))
        S.append(b.S)
        Q.append(b.Q)
    S_all, Q_all = np.concatenate(S), np.concatenate(Q)
    data = Transitions(env_id, seed, S_all[:n_train], Q_all[:n_train], S_all[n_train:],
                       Q_all[n_train:])
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, S_train=data.S_train, Q_train=data.Q_train,
                            S_test=data.S_test, Q_test=data.Q_test)
        tmp.replace(path)
    return data
