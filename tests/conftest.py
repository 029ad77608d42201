"""Hypothesis profiles of the fuzz suite (tests/test_fuzz.py).

Both are derandomized, so that every run tries the same inputs and a failure is reproducible
without a seed database; ``deadline=None`` because the first call of a numba kernel in a
process compiles or loads it from cache, which no per-example deadline would allow for.
``fast`` is the default run's; ``long`` (20 times the inputs) is chosen by
``QBSP_FUZZ_PROFILE=long`` or by selecting the fuzz tests alone with ``pytest -m fuzz``.
"""

import os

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
