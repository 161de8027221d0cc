import pytest
from hypothesis import HealthCheck, settings

from simcache import simulated

# Property tests draw the same examples on every run and machine (derandomize), keep no example database
# between runs and have no per-example deadline: a loaded machine changes how long they take, never whether
# they pass. `--hypothesis-seed` or another profile still explores further by hand.
settings.register_profile("brakesense", derandomize=True, database=None, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("brakesense")


@pytest.fixture(scope="session")
def sim_one():
    return simulated
