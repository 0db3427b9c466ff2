"""Suite-wide settings.

Hypothesis runs derandomized by default, so the suite that passed here is the suite CI runs
(no example found for the first time on the CI machine). To search for new counterexamples,
run with ``HYPOTHESIS_PROFILE=explore`` (random, more examples, failures saved).
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("default", derandomize=True, deadline=None, database=None)
settings.register_profile("explore", max_examples=1000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# Stop, at the end of the session, every child process the suite started and still runs, with
# the process group it leads (tests/child_processes.py); .ci/run then stops the rest of the
# suite's own process group.
from child_processes import SUITE  # noqa: E402  (tests/ is on sys.path for conftest)

SUITE.install()


def pytest_sessionfinish(session: object, exitstatus: int) -> None:
    left = SUITE.stop_all()
    if left:
        print(f"\nconftest: stopped {len(left)} child process(es) left running: {left}")
