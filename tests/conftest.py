"""Test-suite settings shared by every package's tests.

Hypothesis: under CI (``CI`` set, as ``.ci/run`` runs) the property tests draw their examples
from a fixed derivation of each test (``derandomize``), so a CI run is reproducible and a
failure can be rerun exactly; without a deadline, because a loaded 2-core machine can stall any
single example. Locally the default profile keeps exploring new examples on every run.
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
