import pytest
from hypothesis import HealthCheck, settings
from simcache import simulated

# Property tests draw the same examples on every run and machine (derandomize), keep no example
# database between runs and have no per-example deadline: a loaded machine changes how long they
# take, never whether they pass. To explore further by hand, load another profile
# (derandomize=False) or raise max_examples.
settings.register_profile(
    "brakesense",
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("brakesense")


@pytest.fixture(scope="session")
def sim_one():
    return simulated


class FakeClock:
    """Stands in for the ``time`` module of the real-time player (brakesense.sim.traffic): ``sleep``
    advances a virtual clock instead of waiting, so the pacing is checked exactly, however loaded
    the machine is."""

    def __init__(self, start: float = 1_000_000.0) -> None:
        self.now = start
        self.slept = 0.0

    def time(self) -> float:
        return self.now

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += max(s, 0.0)
        self.slept += max(s, 0.0)


@pytest.fixture
def player_clock(monkeypatch):
    import brakesense.io.bus as bus

    clock = FakeClock()
    monkeypatch.setattr(bus, "time", clock)
    return clock
