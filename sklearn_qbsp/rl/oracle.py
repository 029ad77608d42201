"""Oracle files: trained Q-networks saved as plain dicts and loaded as Q-functions.

An oracle file is ``torch.save`` of a dict with the keys ``format`` (1), ``env_id``,
``obs_dim``, ``n_actions``, ``hidden`` (list of hidden widths), ``state_dict`` (of a
:class:`~sklearn_qbsp.rl.dqn.QNetwork`) and ``train`` (hyperparameters, seed, steps and the
evaluation record). It holds only tensors and Python builtins, so it loads with
``torch.load(path, weights_only=True)``: no pickled code runs when loading.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .dqn import QNetwork

FORMAT = 1
SHIPPED = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1", "LunarLander-v3")
_KEYS = ("format", "env_id", "obs_dim", "n_actions", "hidden", "state_dict", "train")


#: Below this many states a forward pass runs on one intra-op thread.
SMALL_BATCH = 1024


@contextmanager
def _threads_for(n_rows: int) -> Iterator[None]:
    """One torch thread for a small batch, then the previous count.

    While an environment is played the oracle sees one or a few states per call: too little
    work to split, and torch's worker threads then spin-wait on each other. On a busy 2-core
    machine that made 2,000 CartPole steps take 44-62 s instead of 1.9 s.
    """
    previous = torch.get_num_threads()
    if n_rows >= SMALL_BATCH or previous == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class TorchOracle:
    """A torch Q-network as a numpy Q-function: (n, obs_dim) states -> (n, n_actions).

    Parameters
    ----------
    network : torch.nn.Module
        Maps a float tensor of states (n, obs_dim) to Q-values (n, n_actions).
    env_id : str or None, default=None
        The environment the network was trained on.
    obs_dim : int
        Dimension of the observations.
    n_actions : int
        Number of actions.
    train_info : dict or None, default=None
        The training record of an oracle file.

    Attributes
    ----------
    network, env_id, obs_dim, n_actions, train_info
        As given.
    """

    def __init__(self, network: torch.nn.Module, *, env_id: str | None = None,
                 obs_dim: int, n_actions: int, train_info: dict | None = None):
        self.network = network
        self.env_id = env_id
        self.obs_dim = int(obs_dim)
        self.n_actions = int(n_actions)
        self.train_info = train_info

    @classmethod
    def from_module(cls, module: torch.nn.Module, *, env_id: str | None = None,
                    obs_dim: int | None = None, n_actions: int | None = None) -> TorchOracle:
        """Wrap a user's torch module.

        ``obs_dim`` and ``n_actions`` default to the module's attributes of those names or to
        the input width of its first and the output width of its last ``torch.nn.Linear``.
        The module is used as it is: put it in eval mode first if it has dropout or batch
        normalisation.

        Parameters
        ----------
        module : torch.nn.Module
            Maps a float tensor of states (n, obs_dim) to Q-values (n, n_actions).
        env_id : str or None, default=None
            The environment, for error messages.
        obs_dim, n_actions : int or None, default=None
            Override what is read from the module.

        Returns
        -------
        oracle : TorchOracle
        """
        linears = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
        if obs_dim is None:
            obs_dim = getattr(module, "obs_dim", linears[0].in_features if linears else None)
        if n_actions is None:
            n_actions = getattr(module, "n_actions",
                                linears[-1].out_features if linears else None)
        if obs_dim is None or n_actions is None:
            raise ValueError(f"cannot infer obs_dim and n_actions of {type(module).__name__}; "
                             "pass them to TorchOracle.from_module")
        return cls(module, env_id=env_id, obs_dim=obs_dim, n_actions=n_actions)

    def __call__(self, X) -> np.ndarray:
        """Q-values of the states ``X``.

        Parameters
        ----------
        X : array-like of shape (n, obs_dim) or (obs_dim,)
            States; a single state gives a single row.

        Returns
        -------
        Q : ndarray of shape (n, n_actions) or (n_actions,), float64
        """
        X = np.asarray(X, dtype=np.float64)
        single = X.ndim == 1
        X2 = X.reshape(1, -1) if single else X
        if X2.ndim != 2 or X2.shape[1] != self.obs_dim:
            got = X.shape[-1] if X.ndim else 0
            raise ValueError(f"oracle for {self.env_id or 'this network'} expects "
                             f"{self.obs_dim} observations, got {got}"
                             + ("" if X.ndim in (1, 2) else f" (array of shape {X.shape})"))
        param = next(self.network.parameters(), None)
        dtype = torch.float32 if param is None else param.dtype
        with torch.no_grad(), _threads_for(len(X2)):
            Q = self.network(torch.as_tensor(X2, dtype=dtype)).cpu().numpy()
        Q = Q.astype(np.float64)
        return Q[0] if single else Q

    def __repr__(self) -> str:
        return (f"TorchOracle(env_id={self.env_id!r}, obs_dim={self.obs_dim}, "
                f"n_actions={self.n_actions})")


def as_oracle(obj):
    """A Q-function from an oracle, an oracle name or file, a torch module, or a callable.

    Parameters
    ----------
    obj : TorchOracle, str, path, torch.nn.Module or callable
        A :class:`TorchOracle` is returned as is; a string or path is loaded with
        :func:`load_oracle`; a torch module is wrapped with :meth:`TorchOracle.from_module`;
        any other callable mapping (n, d) states to (n, m) Q-values is returned as is.

    Returns
    -------
    oracle : callable
    """
    if isinstance(obj, TorchOracle):
        return obj
    if isinstance(obj, str | os.PathLike):
        return load_oracle(obj)
    if isinstance(obj, torch.nn.Module):
        return TorchOracle.from_module(obj)
    if callable(obj):
        return obj
    raise TypeError(f"cannot use a {type(obj).__name__} as an oracle; pass a TorchOracle, "
                    "an oracle name or file, a torch module or a callable")


def _plain(obj):
    """``obj`` made of Python builtins only (what ``weights_only=True`` loads).

    Numpy scalars and arrays, tuples and subclasses of builtins (such as
    ``torch.__version__``) are converted.
    """
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None:
        return None
    for kind in (bool, int, float, str):
        if isinstance(obj, kind):
            return kind(obj)
    raise TypeError(f"cannot store a {type(obj).__name__} in an oracle file")


def save_oracle(net: QNetwork, path: str | os.PathLike, env_id: str, train_info: dict) -> None:
    """Write an oracle file that loads with ``torch.load(path, weights_only=True)``.

    Parameters
    ----------
    net : QNetwork
        The trained network.
    path : str or path-like
        Destination file.
    env_id : str
        The environment the network was trained on.
    train_info : dict
        Hyperparameters, seed, steps and evaluation results (numbers, strings, lists, dicts).
    """
    torch.save({
        "format": FORMAT,
        "env_id": env_id,
        "obs_dim": net.obs_dim,
        "n_actions": net.n_actions,
        "hidden": list(net.hidden),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "train": _plain(train_info),
    }, path)


def _first_line(exc: Exception) -> str:
    """One short line describing ``exc`` (the cause, for torch's weights-only errors)."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker in text:
        detail = text.split(marker, 1)[1].strip().splitlines()
        return f"not loadable with weights_only=True: {detail[0][:120] if detail else ''}"
    lines = text.strip().splitlines()
    return f"{type(exc).__name__}: {lines[0][:120]}" if lines else type(exc).__name__


def _read(path: Path) -> dict:
    """The validated contents of an oracle file."""
    if not path.is_file():
        raise ValueError(f"oracle file {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"oracle file {path} is not a sklearn-qbsp oracle "
                         f"({_first_line(exc)})") from None
    if not isinstance(data, dict):
        raise ValueError(f"oracle file {path} is not a sklearn-qbsp oracle "
                         f"(holds a {type(data).__name__}, not a dict)")
    missing = [key for key in _KEYS if key not in data]
    if missing:
        raise ValueError(f"oracle file {path} is not a sklearn-qbsp oracle "
                         f"(missing {', '.join(missing)})")
    if data["format"] != FORMAT:
        raise ValueError(f"oracle file {path} has format {data['format']!r}; this version "
                         f"reads format {FORMAT}")
    return data


def _check_architecture(data: dict, path) -> None:
    """Check the header's sizes against the weights' shapes, before any network is built.

    The header alone decides the size of the network :func:`load_oracle` allocates, so a
    header claiming hidden widths of 10**9 would otherwise ask for terabytes of memory.
    """
    sizes = [data["obs_dim"], data["n_actions"]]
    hidden = data["hidden"]
    if not isinstance(hidden, list | tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 1
            for n in [*sizes, *hidden]):
        raise ValueError(f"oracle file {path} is not a sklearn-qbsp oracle (obs_dim, "
                         "n_actions and hidden must be positive integers, got "
                         f"{sizes[0]!r}, {sizes[1]!r}, {hidden!r})")
    expected = QNetwork.parameter_shapes(*sizes, hidden)
    weights = data["state_dict"]
    found = ({k: tuple(v.shape) for k, v in weights.items() if isinstance(v, torch.Tensor)}
             if isinstance(weights, dict) else {})
    if found != expected or len(found) != len(weights):
        wrong = sorted(k for k in expected.keys() | found.keys()
                       if expected.get(k) != found.get(k))
        raise ValueError(f"oracle file {path} is not a sklearn-qbsp oracle (network does "
                         f"not match obs_dim={sizes[0]}, n_actions={sizes[1]}, "
                         f"hidden={list(hidden)}: weights {', '.join(wrong[:3]) or 'state_dict'}"
                         " have other shapes)")


def load_oracle(env_id_or_path: str | os.PathLike) -> TorchOracle:
    """Load a shipped oracle by environment id, or an oracle file by path.

    Parameters
    ----------
    env_id_or_path : str or path-like
        One of ``SHIPPED`` (``"CartPole-v1"``, ``"MountainCar-v0"``, ``"Acrobot-v1"``,
        ``"LunarLander-v3"``), or the path of a file written by :func:`save_oracle`.

    Returns
    -------
    oracle : TorchOracle

    Raises
    ------
    ValueError
        With one line, for an unknown id, a missing or corrupt file, or a file whose network
        does not match its header.
    """
    name = os.fspath(env_id_or_path)
    if name in SHIPPED:
        with resources.as_file(resources.files(__package__) / "pretrained" / f"{name}.pt") \
                as shipped:
            data = _read(Path(shipped))
            path = shipped
        if data["env_id"] != name:
            raise ValueError(f"shipped oracle file {path} is for {data['env_id']!r}, "
                             f"not {name!r}")
    elif isinstance(env_id_or_path, os.PathLike) or os.path.sep in name \
            or name.endswith(".pt") or os.path.exists(name):
        path = Path(name)
        data = _read(path)
    else:
        raise ValueError(f"no shipped oracle for {name!r}; shipped: {', '.join(SHIPPED)}")
    _check_architecture(data, path)
    net = QNetwork(data["obs_dim"], data["n_actions"], data["hidden"])
    net.load_state_dict(data["state_dict"])
    net.eval()
    return TorchOracle(net, env_id=data["env_id"], obs_dim=data["obs_dim"],
                       n_actions=data["n_actions"], train_info=data["train"])
