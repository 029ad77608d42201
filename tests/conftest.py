"""Hypothesis profiles of the fuzz suite (tests/test_fuzz.py), and the code payload that the
model-file tests must never run.

Both are derandomized, so that every run tries the same inputs and a failure is reproducible
without a seed database; ``deadline=None`` because the first call of a numba kernel in a
process compiles or loads it from cache, which no per-example deadline would allow for.
``fast`` is the default run's; ``long`` (20 times the inputs) is chosen by
``QBSP_FUZZ_PROFILE=long`` or by selecting the fuzz tests alone with ``pytest -m fuzz``.
"""

import os

import pytest
from hypothesis import HealthCheck, settings

_COMMON = {"derandomize": True, "deadline": None, "database": None,
           "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large,
                                     HealthCheck.filter_too_much]}
settings.register_profile("fast", max_examples=20, **_COMMON)
settings.register_profile("long", max_examples=400, **_COMMON)


def pytest_configure(config):
    profile = os.environ.get("QBSP_FUZZ_PROFILE")
    if profile is None:
        profile = "long" if (config.getoption("markexpr") or "").strip() == "fuzz" else "fast"
    settings.load_profile(profile)


class _CodePayload:
    """Unpickling this creates the marker file: proof that a loader ran the file's code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


@pytest.fixture(scope="session")
def code_payload():
    """The payload class: ``code_payload(marker)`` pickles to a file that, when loaded, creates
    ``marker``. Session-scoped so hypothesis tests can use it."""
    return _CodePayload
