import pytest

from wadc.case.loader import load_case
from wadc.sim.system import build_system


@pytest.fixture(scope="session")
def textbook():
    """Build a textbook-case system for a variant (cached per variant)."""
    cache = {}

    def get(variant="manual"):
        if variant not in cache:
            cache[variant] = build_system(load_case("kundur-textbook", variant=variant))
        return cache[variant]
    return get
