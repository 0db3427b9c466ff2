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
