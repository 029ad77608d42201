"""Peers of Q-BSP, behind one interface: the fidelity and gameplay suites' Q-functions, and
the River and Weka learners of every suite.

Every Q-function peer is a :class:`Peer`: ``fit(S, Q)`` on states (n, d) and the oracle's
Q-values (n, n_actions), ``predict(S) -> (n, n_actions)`` Q-hat, ``n_leaves`` (the total over
its per-action models) and ``info`` (settings and per-model details for the JSON). Single-output
learners get one model per action, all trained on the same transitions.

* :class:`CART` - :class:`sklearn.tree.DecisionTreeRegressor`, either at a total leaf budget
  split evenly across actions, or unrestricted;
* :class:`M5P` - Weka's M5P model tree (a small Java helper, compiled on first use, trains it
  through Weka's API and serves its predictions to Python at full double precision);
* :class:`HTR` - River's ``HoeffdingTreeRegressor(leaf_prediction="model")``, streamed one
  sample at a time;
* :class:`AMF` - River's ``AMFRegressor`` (aggregated Mondrian forest), features scaled to
  [0, 1] with the training minimum and maximum (or a fixed range), streamed;
* :class:`QBSP` - :func:`sklearn_qbsp.rl.distillation.default_student` fed with ``partial_fit``
  in batches of 5,000 (the thesis' protocol);
* :class:`ValueGap` - any of the per-action peers fitted instead on the Q-BSP student's
  targets, the state value and the action gap (:func:`value_gap_targets`).

:func:`viper` is VIPER (Bastani et al., 2018): DAgger with Q-gap-weighted resampling into a
:class:`sklearn.tree.DecisionTreeClassifier`; it has no Q-values, so it only plays
(:class:`TreePolicy` turns its actions into one-hot "Q-values" for
:func:`sklearn_qbsp.rl.evaluate_policy`).

The River peers also learn a stream batch by batch (``partial_fit``, conversion to River's
dicts timed apart), and :class:`SingleOutput` makes any peer a ``fit(X, y)`` regressor: the
speed, stream and regression suites take their River and Weka models from here.

The peers the package never depends on (Weka, River) are installed by
``benchmarks/install_peers.sh``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor

from .data import CACHE_DIR

#: Weka jars tried in order when ``WEKA_JAR`` is not set (Debian's package first).
WEKA_JARS = ("/usr/share/java/weka.jar", "/usr/share/weka/weka.jar",
             "/usr/local/share/java/weka.jar")
#: Batch size of the Q-BSP student's ``partial_fit`` calls (the thesis' protocol).
QBSP_BATCH = 5000


class PeerUnavailable(RuntimeError):
    """A peer's software (Java, Weka, River) is not installed."""


class Peer:
    """Common interface: ``fit(S, Q)``, ``predict(S) -> (n, n_actions)``, ``n_leaves``.

    Attributes
    ----------
    name : str
        Row label in the tables.
    n_leaves : int
        Leaves summed over the per-action models (after ``fit``).
    fit_seconds : float
        Wall time of ``fit`` (for Weka, the model building inside the JVM; JVM start-up and
        file writing excluded).
    info : dict
        Settings and per-model figures, JSON-serialisable.
    """

    name = "peer"

    def __init__(self) -> None:
        self.n_leaves = 0
        self.fit_seconds = float("nan")
        self.info: dict[str, Any] = {}
        self.n_actions = 0

    def fit(self, S: np.ndarray, Q: np.ndarray) -> Peer:
        raise NotImplementedError

    def predict(self, S: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        """Release external resources (a Java process, temporary files)."""


class SingleOutput:
    """A peer as a single-output regressor, ``fit(X, y)`` and ``predict(X) -> (n,)``, for the
    suites that benchmark regressors rather than Q-functions.

    Parameters
    ----------
    peer : Peer
        Fitted on ``y`` as a one-action Q.
    """

    def __init__(self, peer: Peer) -> None:
        self.peer = peer

    def fit(self, X: np.ndarray, y: np.ndarray) -> SingleOutput:
        """Fit the peer on the targets ``y`` of shape (n,)."""
        self.peer.fit(np.asarray(X, dtype=np.float64),
                      np.asarray(y, dtype=np.float64).reshape(-1, 1))
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predictions of shape (n,)."""
        return self.peer.predict(X)[:, 0]

    @property
    def n_leaves(self) -> int:
        """The peer's leaves."""
        return self.peer.n_leaves


# --------------------------------------------------------------------------------------------
# CART


class CART(Peer):
    """One :class:`~sklearn.tree.DecisionTreeRegressor` per action.

    Parameters
    ----------
    total_leaves : int or None
        Total leaf budget, split evenly across actions (``max(2, total // n_actions)`` each);
        None grows unrestricted trees (scikit-learn's defaults).
    seed : int
        ``random_state`` of the trees.
    """

    def __init__(self, total_leaves: int | None = None, seed: int = 0) -> None:
        super().__init__()
        self.total_leaves = total_leaves
        self.seed = seed
        self.name = "CART (unrestricted)" if total_leaves is None else "CART @ Q-BSP leaves"

    def fit(self, S, Q):
        self.n_actions = Q.shape[1]
        per_action = None if self.total_leaves is None else \
            max(2, int(self.total_leaves) // self.n_actions)
        start = time.perf_counter()
        self.models_ = [DecisionTreeRegressor(max_leaf_nodes=per_action, random_state=self.seed)
                        .fit(S, Q[:, a]) for a in range(self.n_actions)]
        self.fit_seconds = time.perf_counter() - start
        leaves = [int(m.get_n_leaves()) for m in self.models_]
        self.n_leaves = sum(leaves)
        self.info = {"max_leaf_nodes_per_action": per_action, "leaves_per_action": leaves}
        return self

    def predict(self, S):
        return np.column_stack([m.predict(S) for m in self.models_])


# --------------------------------------------------------------------------------------------
# Weka M5P

_JAVA_CLASS = "QbspWekaHelper"
_JAVA_SOURCE = r"""
import java.io.*;
import java.util.*;
import weka.classifiers.Classifier;
import weka.core.Instances;
import weka.core.SerializationHelper;
import weka.core.Utils;

/** train <arff> <model-out> <classifier> [options...]: build, save, print timing and model.
 *  serve <model>...: read ARFF blocks ended by a line "%%END" on stdin, answer one line per
 *  instance with every model's prediction (Double.toString, full precision). */
public class QbspWekaHelper {
  public static void main(String[] args) throws Exception {
    if (args[0].equals("train")) {
      Instances data = new Instances(new BufferedReader(new FileReader(args[1])));
      data.setClassIndex(data.numAttributes() - 1);
      Classifier c = (Classifier) Class.forName(args[3]).newInstance();
      String[] opts = Arrays.copyOfRange(args, 4, args.length);
      ((weka.core.OptionHandler) c).setOptions(opts);
      long t0 = System.nanoTime();
      c.buildClassifier(data);
      double sec = (System.nanoTime() - t0) / 1e9;
      SerializationHelper.write(args[2], c);
      System.out.println("%%SECONDS " + sec);
      System.out.println(c.toString());
      return;
    }
    Classifier[] models = new Classifier[args.length - 1];
    for (int i = 1; i < args.length; i++)
      models[i - 1] = (Classifier) SerializationHelper.read(args[i]);
    BufferedReader in = new BufferedReader(new InputStreamReader(System.in));
    PrintWriter out = new PrintWriter(new BufferedWriter(new OutputStreamWriter(System.out)));
    StringBuilder block = new StringBuilder();
    String line;
    while ((line = in.readLine()) != null) {
      if (!line.equals("%%END")) { block.append(line).append('\n'); continue; }
      Instances data = new Instances(new StringReader(block.toString()));
      data.setClassIndex(data.numAttributes() - 1);
      block.setLength(0);
      StringBuilder answer = new StringBuilder();
      for (int r = 0; r < data.numInstances(); r++) {
        for (int m = 0; m < models.length; m++) {
          if (m > 0) answer.append(',');
          answer.append(Double.toString(models[m].classifyInstance(data.instance(r))));
        }
        answer.append('\n');
      }
      out.print(answer);
      out.println("%%DONE");
      out.flush();
    }
  }
}
"""


def weka_jar() -> str:
    """Path of ``weka.jar`` (``WEKA_JAR`` or one of :data:`WEKA_JARS`)."""
    candidates = [os.environ["WEKA_JAR"]] if os.environ.get("WEKA_JAR") else list(WEKA_JARS)
    for jar in candidates:
        if Path(jar).is_file():
            return jar
    raise PeerUnavailable("Weka not found (tried " + ", ".join(candidates) + "); run "
                          "`bash benchmarks/install_peers.sh` or set WEKA_JAR")


def _java_helper() -> tuple[str, str]:
    """``(java, classpath)`` for the compiled helper, compiling it on first use."""
    java, javac = shutil.which("java"), shutil.which("javac")
    if java is None:
        raise PeerUnavailable("java not found; run `bash benchmarks/install_peers.sh`")
    jar = weka_jar()
    build = CACHE_DIR / "java"
    source = build / f"{_JAVA_CLASS}.java"
    compiled = build / f"{_JAVA_CLASS}.class"
    if not compiled.is_file() or not source.is_file() or source.read_text() != _JAVA_SOURCE:
        if javac is None:
            raise PeerUnavailable("javac (a JDK) is needed to compile the Weka helper; run "
                                  "`bash benchmarks/install_peers.sh`")
        build.mkdir(parents=True, exist_ok=True)
        source.write_text(_JAVA_SOURCE)
        proc = subprocess.run([javac, "-nowarn", "-cp", jar, "-d", str(build), str(source)],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise PeerUnavailable(f"compiling the Weka helper failed:\n{proc.stderr[-2000:]}")
    return java, os.pathsep.join([jar, str(build)])


def weka_version() -> str | None:
    """Weka's version string, or None when Weka or Java is missing."""
    try:
        java, cp = shutil.which("java"), weka_jar()
    except PeerUnavailable:
        return None
    if java is None:
        return None
    proc = subprocess.run([java, "-cp", cp, "weka.core.Version"], capture_output=True,
                          text=True, check=False)
    return proc.stdout.strip().splitlines()[0] if proc.returncode == 0 and proc.stdout else None


def _arff(S: np.ndarray, y: np.ndarray | None) -> str:
    """An ARFF document of ``S`` with a numeric class ``y`` (``?`` when None)."""
    d = S.shape[1]
    lines = ["@relation qbsp", *(f"@attribute x{j} numeric" for j in range(d)),
             "@attribute q numeric", "@data"]
    cls = ["?"] * len(S) if y is None else [repr(float(v)) for v in y]
    lines += [",".join(map(repr, row)) + "," + c for row, c in zip(S.tolist(), cls, strict=True)]
    return "\n".join(lines) + "\n"


class M5P(Peer):
    """Weka's M5P model tree, one per action.

    Parameters
    ----------
    min_instances : int, default=4
        ``-M``, Weka's minimum number of instances per leaf (4 is Weka's default). All other
        settings are Weka's defaults: pruned tree, smoothed predictions, model (not
        regression) tree.
    heap : str, default="2g"
        JVM ``-Xmx``.
    """

    def __init__(self, min_instances: int = 4, heap: str = "2g", cache: bool = True) -> None:
        super().__init__()
        self.min_instances = int(min_instances)
        self.heap = heap
        self.cache = cache
        self.name = "M5P (Weka defaults, M=4)" if self.min_instances == 4 else \
            f"M5P (M={self.min_instances})"
        self._proc: subprocess.Popen | None = None
        self._dir: str | None = None

    def _train_one(self, java: str, cp: str, S: np.ndarray, y: np.ndarray) -> dict:
        """Train (or load from the cache) one M5P on ``(S, y)``; its model file and figures."""
        text = _arff(S, y)
        options = ["-M", str(self.min_instances)]
        key = hashlib.sha256((text + " ".join(options)).encode()).hexdigest()[:24]
        folder = CACHE_DIR / "m5p" if self.cache else Path(self._dir)
        model, meta = folder / f"{key}.model", folder / f"{key}.json"
        if self.cache and model.is_file() and meta.is_file():
            return {**json.loads(meta.read_text()), "model": str(model), "cached": True}
        folder.mkdir(parents=True, exist_ok=True)
        train = Path(self._dir) / "train.arff"
        train.write_text(text)
        proc = subprocess.run([java, f"-Xmx{self.heap}", "-cp", cp, _JAVA_CLASS, "train",
                               str(train), str(model), "weka.classifiers.trees.M5P", *options],
                              capture_output=True, text=True, check=False)
        train.unlink()
        if proc.returncode != 0:
            raise RuntimeError(f"M5P training failed: {proc.stderr[-2000:]}")
        found = re.search(r"Number of Rules\s*:\s*(\d+)", proc.stdout)
        sec = re.search(r"%%SECONDS (\S+)", proc.stdout)
        if found is None or sec is None:
            raise RuntimeError(f"unexpected M5P output:\n{proc.stdout[-2000:]}")
        record = {"leaves": int(found.group(1)), "seconds": float(sec.group(1)),
                  "text": proc.stdout.split("\n", 1)[1]}
        meta.write_text(json.dumps(record))
        return {**record, "model": str(model), "cached": False}

    def fit(self, S, Q):
        java, cp = _java_helper()
        self.close()
        self._dir = tempfile.mkdtemp(prefix="qbsp_m5p_")
        self.n_actions = Q.shape[1]
        fitted = [self._train_one(java, cp, S, Q[:, a]) for a in range(self.n_actions)]
        self.model_files_ = [f["model"] for f in fitted]
        self.model_texts_ = [f["text"] for f in fitted]
        leaves = [f["leaves"] for f in fitted]
        seconds = [f["seconds"] for f in fitted]
        self.n_leaves = sum(leaves)
        self.fit_seconds = float(sum(seconds))
        self.info = {"options": f"-M {self.min_instances} (Weka defaults otherwise: pruned, "
                     "smoothed model tree)", "leaves_per_action": leaves,
                     "build_seconds_per_action": seconds,
                     "loaded_from_cache": [f["cached"] for f in fitted],
                     "seconds_note": "model building inside the JVM (JVM start-up and ARFF "
                     "writing excluded); a cached model reports its original build time"}
        return self

    def _server(self) -> subprocess.Popen:
        if self._proc is None or self._proc.poll() is not None:
            java, cp = _java_helper()
            self._proc = subprocess.Popen([java, f"-Xmx{self.heap}", "-cp", cp, _JAVA_CLASS,
                                           "serve", *self.model_files_],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          text=True, bufsize=1 << 16)
        return self._proc

    def predict(self, S):
        S = np.atleast_2d(np.asarray(S, dtype=np.float64))
        proc = self._server()
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(_arff(S, None) + "%%END\n")
        proc.stdin.flush()
        rows = []
        for line in iter(proc.stdout.readline, ""):
            if line.startswith("%%DONE"):
                break
            rows.append([float(v) for v in line.split(",")])
        if len(rows) != len(S):
            raise RuntimeError(f"the Weka helper answered {len(rows)} rows for {len(S)}")
        return np.asarray(rows, dtype=np.float64).reshape(len(S), self.n_actions)

    def close(self):
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.stdin.close()
                try:
                    self._proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
            self._proc = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    def __deepcopy__(self, memo):
        raise TypeError("M5P holds a Java process and temporary files; refit instead")


# --------------------------------------------------------------------------------------------
# River


def _river():
    try:
        import river  # noqa: F401
        from river import forest, tree
    except ImportError as exc:
        raise PeerUnavailable("river is not installed; run `bash benchmarks/install_peers.sh`"
                              ) from exc
    return forest, tree


def river_rows(X: np.ndarray) -> list[dict[str, float]]:
    """River feature dicts ``{"x0": ..., "x1": ...}`` of the rows of ``X``."""
    names = [f"x{j}" for j in range(X.shape[1])]
    return [dict(zip(names, row, strict=True)) for row in X.tolist()]


class _RiverPeer(Peer):
    """One River regressor per action, streamed in the order of the transitions.

    ``fit`` starts afresh; ``partial_fit`` goes on from what was learnt, so a stream can be
    fed batch by batch. ``fit_seconds`` sums only the ``learn_one`` calls and
    ``convert_seconds`` the conversion of numpy rows to River's dicts, both over every call
    since the models were made.
    """

    def __init__(self) -> None:
        super().__init__()
        self.models_: list = []
        self.convert_seconds = float("nan")

    def _make(self):
        raise NotImplementedError

    def _count(self) -> None:
        raise NotImplementedError

    def _new(self, S: np.ndarray, Q: np.ndarray, whole: bool) -> None:
        """Fresh models for the columns of ``Q``; ``whole``: ``S`` is the whole training set."""
        self.n_actions = Q.shape[1]
        self.models_ = [self._make() for _ in range(self.n_actions)]
        self.fit_seconds = self.convert_seconds = 0.0

    def inputs(self, S: np.ndarray) -> list[dict[str, float]]:
        """The rows of ``S`` as the dicts ``learn_one`` and ``predict_one`` take."""
        return river_rows(S)

    def fit(self, S, Q):
        self._new(S, Q, whole=True)
        return self._learn(S, Q)

    def partial_fit(self, S: np.ndarray, Q: np.ndarray) -> _RiverPeer:
        """Learn the rows of ``(S, Q)`` one at a time after those already learnt."""
        if not self.models_:
            self._new(S, Q, whole=False)
        return self._learn(S, Q)

    def _learn(self, S: np.ndarray, Q: np.ndarray) -> _RiverPeer:
        start = time.perf_counter()
        rows = self.inputs(S)
        columns = [Q[:, a].tolist() for a in range(self.n_actions)]
        converted = time.perf_counter()
        # Model by model rather than row by row: the models are independent, and the inner
        # loop is then the bare learn_one loop the speed suite times against Q-BSP.
        for model, values in zip(self.models_, columns, strict=True):
            for x, value in zip(rows, values, strict=True):
                model.learn_one(x, value)
        self.fit_seconds += time.perf_counter() - converted
        self.convert_seconds += converted - start
        self._count()
        return self

    def predict_inputs(self, rows: list[dict[str, float]]) -> np.ndarray:
        """Predictions (n, n_actions) for rows already converted by :meth:`inputs`."""
        pred = np.array([[m.predict_one(x) for x in rows] for m in self.models_],
                        dtype=np.float64)
        return pred.reshape(self.n_actions, len(rows)).T

    def predict(self, S):
        return self.predict_inputs(self.inputs(np.atleast_2d(np.asarray(S, dtype=np.float64))))


class HTR(_RiverPeer):
    """River's ``HoeffdingTreeRegressor(leaf_prediction="model")`` per action (FIMT-DD
    lineage: linear models in the leaves; River's defaults otherwise)."""

    name = "HTR (River, model leaves)"

    def _make(self):
        _, tree = _river()
        return tree.HoeffdingTreeRegressor(leaf_prediction="model")

    def _count(self):
        leaves = [int(m.n_leaves) for m in self.models_]
        self.n_leaves = sum(leaves)
        self.info = {"options": 'leaf_prediction="model", River defaults otherwise',
                     "leaves_per_action": leaves,
                     "height_per_action": [int(m.height) for m in self.models_]}


class AMF(_RiverPeer):
    """River's ``AMFRegressor`` per action, on features mapped to [0, 1] (values outside the
    range are clipped), since AMF assumes features in [0, 1].

    Parameters
    ----------
    n_estimators : int, default=10
        Mondrian trees per forest (River's default).
    seed : int, default=0
        The forests' seed.
    feature_range : (float, float) or None, default=None
        The bounds mapped to 0 and 1, the same for every feature: for a stream whose range is
        not known before it is learnt (``partial_fit`` needs them). None: each feature's
        minimum and maximum over the training set given to ``fit``.
    """

    name = "AMF (River, 10 trees)"

    def __init__(self, n_estimators: int = 10, seed: int = 0,
                 feature_range: tuple[float, float] | None = None) -> None:
        super().__init__()
        self.n_estimators = n_estimators
        self.seed = seed
        self.feature_range = feature_range
        if n_estimators != 10:
            self.name = f"AMF (River, {n_estimators} trees)"

    def _make(self):
        forest, _ = _river()
        return forest.AMFRegressor(n_estimators=self.n_estimators, seed=self.seed)

    def _new(self, S, Q, whole):
        if self.feature_range is not None:
            low, high = (np.full(S.shape[1], float(v)) for v in self.feature_range)
        elif whole:
            low, high = S.min(axis=0), S.max(axis=0)
        else:
            raise ValueError("AMF.partial_fit needs feature_range: the first batch's range "
                             "is not the stream's")
        self.low_ = low
        self.span_ = np.where(high > low, high - low, 1.0)
        super()._new(S, Q, whole)

    def inputs(self, S):
        return river_rows(np.clip((S - self.low_) / self.span_, 0.0, 1.0))

    def _count(self):
        per_tree = []
        for model in self.models_:
            nodes = [getattr(t, "_n_nodes", None) for t in model.data]
            per_tree.append([None if n is None else (int(n) + 1) // 2 for n in nodes])
        known = [n for trees in per_tree for n in trees if n is not None]
        self.n_leaves = int(sum(known))
        scaling = ("features min-max scaled on the training set" if self.feature_range is None
                   else f"features mapped from {list(self.feature_range)} to [0, 1]")
        self.info = {"options": f"n_estimators={self.n_estimators}, seed={self.seed}, River "
                     f"defaults otherwise; {scaling}",
                     "n_estimators": self.n_estimators,
                     "leaves_per_tree_per_action": per_tree,
                     "mean_leaves_per_tree": float(np.mean(known)) if known else None,
                     "leaves_note": "leaves = (nodes + 1) / 2 of each binary Mondrian tree, "
                     "summed over the trees of every action's forest"}


# --------------------------------------------------------------------------------------------
# Q-BSP


class QBSP(Peer):
    """:func:`sklearn_qbsp.rl.distillation.default_student` streamed with ``partial_fit``.

    Parameters
    ----------
    seed : int
        The student's ``random_state``.
    batch : int, default=5000
        Transitions per ``partial_fit`` call.
    estimator : regressor with partial_fit, optional
        Replaces the default student (e.g. another leaf budget).
    """

    name = "Q-BSP (default student)"

    def __init__(self, seed: int = 0, batch: int = QBSP_BATCH, estimator=None) -> None:
        super().__init__()
        self.seed, self.batch, self.estimator = seed, batch, estimator

    def fit(self, S, Q):
        from sklearn_qbsp.rl.distillation import default_student

        self.n_actions = Q.shape[1]
        self.model_ = default_student(self.n_actions, self.seed) if self.estimator is None \
            else copy.deepcopy(self.estimator)
        start = time.perf_counter()
        for lo in range(0, len(S), self.batch):
            self.model_.partial_fit(S[lo:lo + self.batch], Q[lo:lo + self.batch])
        self.fit_seconds = time.perf_counter() - start
        self.n_leaves = int(self.model_.get_n_leaves())
        self.info = {"estimator": repr(self.model_), "batch": self.batch,
                     "n_batches": -(-len(S) // self.batch)}
        return self

    def predict(self, S):
        return np.asarray(self.model_.predict(S), dtype=np.float64).reshape(len(S), -1)


class QBSPLinear(QBSP):
    """:class:`QBSP` with ``leaf_model="linear"``: the same student, leaf budget and stream,
    with a Bayesian linear model in every leaf."""

    name = "Q-BSP (linear leaves)"

    def fit(self, S, Q):
        if self.estimator is None:
            from sklearn_qbsp.rl.distillation import default_student

            self.estimator = default_student(Q.shape[1], self.seed).set_params(
                leaf_model="linear")
        return super().fit(S, Q)


# --------------------------------------------------------------------------------------------
# The Q-BSP student's targets


def value_gap_targets(Q: np.ndarray) -> np.ndarray:
    """The targets the Q-BSP student fits, as the columns of one array.

    Column 0 is the state value ``V = mean_a Q``; then the gap ``Q_0 - Q_1`` (two actions) or
    the advantages ``A_a = Q_a - V`` (one column per action otherwise). They are
    :class:`sklearn_qbsp.DuelingQBSPRegressor`'s own targets, taken from it rather than
    derived again, before the compression ``s * asinh(A / s)`` its advantage trees fit by
    default (``advantage_scale``): a peer fitted on them fits the raw gap.

    Parameters
    ----------
    Q : ndarray of shape (n, n_actions)
        Q-values.

    Returns
    -------
    targets : ndarray of shape (n, 2) for two actions, (n, 1 + n_actions) otherwise
    """
    from sklearn_qbsp import DuelingQBSPRegressor

    value, advantage = DuelingQBSPRegressor()._targets(np.asarray(Q, dtype=np.float64))
    return np.column_stack((value, advantage))


def q_from_value_gap(targets: np.ndarray, n_actions: int) -> np.ndarray:
    """Q-values from (predicted) columns of :func:`value_gap_targets`, composed as
    :meth:`sklearn_qbsp.DuelingQBSPRegressor.predict` composes its trees' predictions.

    Parameters
    ----------
    targets : ndarray of shape (n, 2) or (n, 1 + n_actions)
        ``V`` and the gap, or ``V`` and the advantages.
    n_actions : int
        Actions of the Q-values.

    Returns
    -------
    Q : ndarray of shape (n, n_actions)
        ``V + gap / 2`` and ``V - gap / 2`` for two actions, ``V + A_a`` otherwise.
    """
    value, advantage = targets[:, :1], targets[:, 1:]
    if n_actions == 2:
        advantage = np.column_stack((advantage[:, 0] / 2, -advantage[:, 0] / 2))
    return value + advantage


class ValueGap(Peer):
    """A peer fitted on the Q-BSP student's targets (``V`` and the action gap) instead of on
    each action's Q, its predictions composed back into Q-values as the student's are.

    The per-action peers and the Q-BSP student differ in two ways, the model and the
    parameterisation of Q; fitting a peer on :func:`value_gap_targets` keeps its model and
    takes the student's parameterisation, so the tables tell the two apart.

    Parameters
    ----------
    peer : Peer
        An unfitted peer with one model per target column (CART, M5P, HTR, AMF); a CART leaf
        budget is then split across the columns as it is across actions, like the student's
        across its value and advantage trees.
    """

    def __init__(self, peer: Peer) -> None:
        super().__init__()
        self.peer = peer
        self.name = f"{peer.name} on (V, gap)"

    def fit(self, S, Q):
        self.n_actions = Q.shape[1]
        self.peer.fit(S, value_gap_targets(Q))
        self.n_leaves, self.fit_seconds = self.peer.n_leaves, self.peer.fit_seconds
        self.info = {**self.peer.info,
                     "targets": "columns V = mean_a Q, then Q_0 - Q_1 (two actions) or "
                     "A_a = Q_a - V; the per-action figures are per column"}
        return self

    def predict(self, S):
        return q_from_value_gap(self.peer.predict(S), self.n_actions)

    def close(self):
        self.peer.close()


def fidelity_peers(qbsp_leaves: int, seed: int, m5p_matched: int | None = None,
                   include: tuple[str, ...] = ("cart", "cart_full", "m5p", "htr", "amf"),
                   value_gap: bool = False) -> list[Peer]:
    """The Q-function peers of the fidelity suite, unfitted.

    ``qbsp_leaves`` is the Q-BSP student's leaf count (the CART budget); ``m5p_matched`` adds
    an M5P at that ``-M`` next to the default one; ``value_gap`` follows every peer with the
    same peer fitted on the student's targets (:class:`ValueGap`).
    """
    def made() -> list[Peer]:
        peers: list[Peer] = []
        if "cart" in include:
            peers.append(CART(qbsp_leaves, seed))
        if "cart_full" in include:
            peers.append(CART(None, seed))
        if "m5p" in include:
            peers.append(M5P())
            if m5p_matched is not None and m5p_matched != 4:
                peers.append(M5P(m5p_matched))
        if "htr" in include:
            peers.append(HTR())
        if "amf" in include:
            peers.append(AMF(seed=seed))
        return peers

    if not value_gap:
        return made()
    # Side by side, each row on Q next to the same model on (V, gap).
    return [peer for pair in zip(made(), made(), strict=True)
            for peer in (pair[0], ValueGap(pair[1]))]


# --------------------------------------------------------------------------------------------
# VIPER


class TreePolicy:
    """A classifier's actions as one-hot Q-values, so Q-function tools can play it.

    ``predict(S)`` is (n, n_actions) with 1 at the predicted action and 0 elsewhere.
    """

    def __init__(self, classifier, n_actions: int) -> None:
        self.classifier = classifier
        self.n_actions = int(n_actions)

    def predict(self, S):
        actions = np.asarray(self.classifier.predict(np.atleast_2d(S)), dtype=np.int64)
        out = np.zeros((len(actions), self.n_actions))
        out[np.arange(len(actions)), actions] = 1.0
        return out

    __call__ = predict

    def get_n_leaves(self) -> int:
        return int(self.classifier.get_n_leaves())


def viper(env_id: str, oracle=None, max_leaf_nodes: int = 32, iterations: int = 8,
          batch_size: int = 5000, seed: int = 0, *, eval_episodes: int = 20,
          max_episode_steps: int | None = None, return_history: bool = False):
    """VIPER (Bastani, Pu and Solar-Lezama, 2018): a decision-tree policy by Q-DAgger.

    Iteration 0 plays the oracle; iteration ``i > 0`` plays the previous tree. Every visited
    state is labelled with the oracle's greedy action and its Q-values; the aggregated data
    set is resampled (with replacement, as many draws as states) with probabilities
    proportional to ``max_a Q(s, a) - min_a Q(s, a)``, and a
    :class:`~sklearn.tree.DecisionTreeClassifier` with ``max_leaf_nodes`` leaves is fitted
    to the resample. The iterate with the best mean return over ``eval_episodes`` episodes
    (seeds ``seed + 3,000,000 + k``, never used by the suites' final evaluation) is returned.

    Parameters
    ----------
    env_id : str
        A gymnasium environment with Box observations and Discrete actions.
    oracle : str, callable, torch module or None, default=None
        The teacher (None: the shipped oracle of ``env_id``), as in
        :func:`sklearn_qbsp.rl.distill`.
    max_leaf_nodes : int, default=32
        Leaf budget of the tree.
    iterations : int, default=8
        DAgger iterations (each collects ``batch_size`` transitions).
    batch_size : int, default=5000
        Transitions per iteration.
    seed : int, default=0
        Seeds the rollouts, the resampling and the trees.
    eval_episodes : int, default=20
        Episodes per iterate to pick the best.
    max_episode_steps : int or None, default=None
        Episode cap (gymnasium's own when None).
    return_history : bool, default=False
        Also return a list of per-iteration dicts (samples, leaves, mean return).

    Returns
    -------
    tree : DecisionTreeClassifier
        The best iterate; its ``classes_`` are action indices (ints).
    history : list of dict
        Only with ``return_history=True``.
    """
    from sklearn_qbsp.rl import as_oracle
    from sklearn_qbsp.rl.evaluate import evaluate_policy
    from sklearn_qbsp.rl.rollouts import RolloutStream

    teacher = as_oracle(env_id if oracle is None else oracle)
    stream = RolloutStream(env_id, teacher, seed=seed, max_episode_steps=max_episode_steps)
    n_actions = int(stream.env.action_space.n)
    rng = np.random.default_rng(seed)
    S_parts, Q_parts, history = [], [], []
    best, best_return, policy = None, -np.inf, None
    for it in range(iterations):
        batch = stream.batch(batch_size, student=None if policy is None else policy.predict,
                             beta=1.0 if policy is None else 0.0)
        S_parts.append(batch.S)
        Q_parts.append(batch.Q)
        S, Q = np.concatenate(S_parts), np.concatenate(Q_parts)
        gap = Q.max(axis=1) - Q.min(axis=1)
        p = gap / gap.sum() if gap.sum() > 0 else None
        idx = rng.choice(len(S), size=len(S), replace=True, p=p)
        tree = DecisionTreeClassifier(max_leaf_nodes=max_leaf_nodes, random_state=seed)
        tree.fit(S[idx], Q[idx].argmax(axis=1))
        policy = TreePolicy(tree, n_actions)
        mean_ret, _ = evaluate_policy(env_id, policy, n_episodes=eval_episodes,
                                      seed=seed + 3_000_000,
                                      max_episode_steps=max_episode_steps)
        history.append({"iteration": it, "n_samples": len(S),
                        "leaves": int(tree.get_n_leaves()), "mean_return": float(mean_ret)})
        if best is None or mean_ret > best_return:
            best, best_return = tree, mean_ret
    return (best, history) if return_history else best
