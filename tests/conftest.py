import os
import tempfile

import pytest

from wadc.case.loader import load_case
from wadc.sim.system import build_system

# one compile of the complete set of simulator kernels serves every case of the suite (the default, a set
# per case's device models, would compile some twenty sets); tests of the per-case sets ask for them
os.environ.setdefault("WADC_KERNELS", "complete")
# numba's kernels unless a test asks for the ahead-of-time ones (a user's `wadc warmup` must not change the suite)
os.environ.setdefault("WADC_AOT", "0")
# wadc's own cache (pivot sequences, ahead-of-time kernels) in a folder of the run's, not the user's
os.environ.setdefault("WADC_CACHE_DIR", tempfile.mkdtemp(prefix="wadc-test-cache-"))


@pytest.fixture(scope="session")
def textbook():
    """Build a textbook-case system for a variant (cached per variant)."""
    cache = {}

    def get(variant="manual"):
        if variant not in cache:
            cache[variant] = build_system(load_case("kundur-textbook", variant=variant))
        return cache[variant]
    return get
