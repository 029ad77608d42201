"""The qbsp command without distilling: model files, exit statuses, errors and help."""

import argparse
import pickle

import joblib
import numpy as np
import pytest
from sklearn.linear_model import LinearRegression

import sklearn_qbsp
from sklearn_qbsp import QBSPRegressor, persist
from sklearn_qbsp.cli import EXIT_CRASH, main, parser

NAMES = {"feature_names": ["cart_position", "cart_velocity", "pole_angle",
                           "pole_angular_velocity"], "action_names": ["push_left", "push_right"]}


@pytest.fixture(scope="module")
def one_way():
    """A CartPole-shaped student that always pushes right: unsafe within 10 steps."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    Q = np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0]))
    return QBSPRegressor(max_leaf_nodes=2, n_particles=3, random_state=0).fit(X, Q)


@pytest.fixture
def student(one_way, tmp_path):
    path = tmp_path / "CartPole-v1.npz"
    persist.save(one_way, path, info={"env_id": "CartPole-v1", **NAMES})
    return path


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err
    assert err.startswith("qbsp: error:") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err


def test_rules_reads_the_npz_format(student, capsys):
    assert main(["rules", str(student)]) == 0
    assert "push_left" in capsys.readouterr().out


def test_a_pickle_is_refused_without_trust_pickle_and_never_runs(tmp_path, capsys,
                                                                 code_payload):
    marker = tmp_path / "ran"
    evil = tmp_path / "CartPole-v1.joblib"
    evil.write_bytes(pickle.dumps(code_payload(marker)))
    for command in ("rules", "evaluate", "explain", "verify"):
        assert main([command, str(evil)]) == 2
        _one_line_error(capsys, "not a sklearn-qbsp model file (.npz)", "--trust-pickle")
        assert not marker.exists()
    # The payload is live: with the flag the file is unpickled, which runs it.
    assert main(["rules", str(evil), "--trust-pickle"]) == 2
    assert marker.exists()
    _one_line_error(capsys, "is not a model saved by 'qbsp distill'")


def test_trust_pickle_reads_an_old_joblib_file(one_way, tmp_path, capsys):
    path = tmp_path / "old.joblib"
    joblib.dump({"env_id": "CartPole-v1", "oracle": "CartPole-v1", "model": one_way}, path)
    assert main(["rules", str(path)]) == 2
    _one_line_error(capsys, "--trust-pickle")
    pytest.importorskip("gymnasium")  # the names of an old file come from sklearn_qbsp.rl
    pytest.importorskip("torch")
    assert main(["rules", str(path), "--trust-pickle"]) == 0
    assert "push_left" in capsys.readouterr().out


def test_files_holding_something_else_are_usage_errors(one_way, tmp_path, capsys):
    other = tmp_path / "other.joblib"
    joblib.dump({"env_id": "CartPole-v1", "model": LinearRegression()}, other)
    assert main(["rules", str(other), "--trust-pickle"]) == 2
    _one_line_error(capsys, "holds a LinearRegression, not one of QBSPRegressor")
    bare = tmp_path / "bare.npz"
    persist.save(one_way, bare)
    assert main(["rules", str(bare)]) == 2
    _one_line_error(capsys, "holds a QBSPRegressor but no environment id")
    tampered = tmp_path / "tampered.npz"
    tampered.write_bytes(bare.read_bytes()[:200])
    assert main(["rules", str(tampered)]) == 2
    _one_line_error(capsys, "is not a sklearn-qbsp model file")
    assert main(["rules", str(tmp_path / "absent.npz")]) == 2
    _one_line_error(capsys, "no such model file")


@pytest.mark.parametrize(("option", "value", "message"), [
    ("--bound", "nan", "--bound must be a finite number > 0, got nan"),
    ("--bound", "inf", "--bound must be a finite number > 0, got inf"),
    ("--bound", "0", "--bound must be a finite number > 0"),
    ("--init", "-0.1", "--init must be a finite number >= 0"),
    ("--init", "inf", "--init must be a finite number >= 0"),
    ("--timeout", "nan", "--timeout must be a finite number > 0"),
    ("--horizon", "0", "--horizon must be >= 1"),
])
def test_verify_rejects_bad_numbers_in_one_line(student, capsys, option, value, message):
    pytest.importorskip("z3")
    assert main(["verify", str(student), option, value]) == 2
    _one_line_error(capsys, message)


def test_verify_rejects_a_model_that_does_not_fit_its_environment(tmp_path, capsys):
    pytest.importorskip("z3")
    X = np.random.default_rng(0).normal(size=(60, 3))
    model = QBSPRegressor(n_particles=2, max_leaf_nodes=2).fit(X, np.c_[X[:, 0], -X[:, 0]])
    path = tmp_path / "three.npz"
    persist.save(model, path, info={"env_id": "CartPole-v1"})
    assert main(["verify", str(path)]) == 2
    _one_line_error(capsys, "3 features and 2 outputs; a CartPole-v1 student has 4 and 2")
    persist.save(model, path, info={"env_id": "MountainCar-v0"})
    assert main(["verify", str(path)]) == 2
    _one_line_error(capsys, "3 features and 2 outputs; a MountainCar-v0 student has 2 and 3")


def test_verify_exit_statuses(student, capsys, monkeypatch):
    z3 = pytest.importorskip("z3")
    del z3
    assert main(["verify", str(student), "--horizon", "10", "--timeout", "60"]) == 1
    assert "counterexample" in capsys.readouterr().out

    import sklearn_qbsp.verify as verify

    def result(status):
        return lambda *args, **kwargs: verify.SafetyResult(
            status, 10, 10 if status == "proved" else 3, 0.1, reason="timeout")

    for status, code in (("proved", 0), ("unknown", 3)):
        monkeypatch.setattr(verify, "bounded_safety", result(status))
        assert main(["verify", str(student)]) == code
        assert status in capsys.readouterr().out


def test_verify_method_picks_the_search(student, capsys, monkeypatch):
    pytest.importorskip("z3")
    import sklearn_qbsp.verify as verify

    seen = []

    def fake(*args, **kwargs):
        seen.append(kwargs["method"])
        return verify.SafetyResult("proved", 10, 10, 0.1)

    monkeypatch.setattr(verify, "bounded_safety", fake)
    assert main(["verify", str(student)]) == 0
    assert main(["verify", str(student), "--method", "chained"]) == 0
    assert seen == ["pieces", "chained"]
    with pytest.raises(SystemExit) as exit_info:  # argparse's own usage error
        main(["verify", str(student), "--method", "smt"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'smt'" in capsys.readouterr().err


def test_unexpected_errors_are_crash_reports(student, capsys, monkeypatch):
    import sklearn_qbsp.export as export

    def broken(*args, **kwargs):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(export, "export_text", broken)
    assert main(["rules", str(student)]) == EXIT_CRASH == 70
    err = capsys.readouterr().err
    assert "Traceback" in err and "an internal inconsistency" in err and "internal error" in err

    def missing(name):
        def fail(*args, **kwargs):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return fail

    monkeypatch.setattr(export, "export_text", missing("z3"))
    assert main(["rules", str(student)]) == 2
    _one_line_error(capsys, "z3 is missing; install the verify extra")
    # A module that no extra brings is not the user's to install: a bug, reported as one.
    monkeypatch.setattr(export, "export_text", missing("sklearn_qbsp.gone"))
    assert main(["rules", str(student)]) == EXIT_CRASH
    assert "Traceback" in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"qbsp {sklearn_qbsp.__version__}"


def _subparsers(top: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_help_is_plain_text_and_shows_every_default():
    top = parser()
    commands = _subparsers(top)
    assert set(commands) == {"distill", "evaluate", "rules", "explain", "verify"}
    for name, sub in [("qbsp", top), *commands.items()]:
        text = sub.format_help()
        assert "``" not in text and ":func:" not in text, name
        options = [a for a in sub._actions if a.option_strings
                   and not isinstance(a, argparse._HelpAction | argparse._VersionAction)]
        assert all(a.help for a in sub._actions), name
        assert text.count("(default:") == len(options) + sum(
            1 for a in sub._actions if not a.option_strings and a.nargs == "?"), name
    verify = commands["verify"].format_help()
    assert "Z3" not in verify and "pieces" in verify
    for status in ("0   proved", "1   counterexample", "2   usage", "3   unknown", "70  internal"):
        assert status in verify
    assert "--trust-pickle" in verify and "run any code" in verify


@pytest.mark.parametrize("command", ["evaluate", "explain"])
def test_a_model_that_does_not_fit_its_environment_is_a_usage_error(tmp_path, capsys, command):
    # Found by the fuzz suite: evaluate played the 4-feature states into a 3-feature model
    # and crashed with status 70.
    pytest.importorskip("gymnasium")
    X = np.random.default_rng(0).normal(size=(60, 3))
    model = QBSPRegressor(n_particles=2, max_leaf_nodes=2).fit(X, np.c_[X[:, 0], -X[:, 0]])
    path = tmp_path / "three.npz"
    persist.save(model, path, info={"env_id": "CartPole-v1"})
    assert main([command, str(path)]) == 2
    _one_line_error(capsys, "3 features and 2 outputs; a CartPole-v1 student has 4 and 2")
