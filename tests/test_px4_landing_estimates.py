"""On real PX4 SITL (SIH): the adaptive estimates hold while the ground may carry the vehicle.

Two missions on fresh PX4 (``tools.px4_flight.fly_many``), the companion's shipped configuration; m_hat
from the flights' .tlog control records (``read_control``, the phase column). Where the ground may meet the
vehicle (from the start of the landing crawl: the real ground is anywhere from there on, docs/companion.md
"Flight sequence" 6) m_hat does not move at all, so the landing ends with the m_hat of the crawl's start,
within LANDING_BOUND (3 %) of it; the unfrozen law loses at least 4 % there (docs/derivation.md, "Adaptation
on the ground"). Over the whole landing the bound is PX4_DESCENT_BOUND: before the crawl the vehicle flies
free, and on EKF2's GPS-grade estimate the descent's own adaptation moves m_hat by up to 4.1 % between the
descent's start and the crawl's (measured in 4 flights; mid-descent by up to 6.6 %; 0.4 to 2.6 % on the mock's
estimate, tests/test_landing_estimates.py). Without a PX4 build they skip.
"""

from __future__ import annotations

import numpy as np
import pytest
from px4_results import landing_m_hat

from tools import px4_sitl
from tools.px4_flight import FlightSpec, fly_many

pytestmark = pytest.mark.skipif(px4_sitl.px4_sitl_script() is None, reason=px4_sitl.missing_reason())

MISSIONS = ("paper_takeoff_hover_land", "circle")
LANDING_BOUND = 0.03
SPEED = 2.0                  # PX4's speed factor (px4-sitl -s), the companion's --speed
PX4_DESCENT_BOUND = 0.06


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    root = tmp_path_factory.mktemp("px4_landing_estimates")
    return {f.spec.mission: f for f in fly_many([FlightSpec(name, speed=SPEED) for name in MISSIONS], concurrency=2,
                                                 log_root=root)}


@pytest.mark.parametrize("name", MISSIONS)
def test_px4_landing_keeps_m_hat(flights, name):
    flight = flights[name]
    assert flight.returncode == 0, (flight.error, flight.stdout[-3000:], flight.stderr[-2000:])
    start, crawl_start, on_crawl = landing_m_hat(flight)
    assert np.all(on_crawl == crawl_start), (crawl_start, on_crawl.min(), on_crawl.max())
    assert abs(on_crawl[-1] / crawl_start - 1.0) < LANDING_BOUND
    assert abs(on_crawl[-1] / start - 1.0) < PX4_DESCENT_BOUND, (start, crawl_start, on_crawl[-1])
