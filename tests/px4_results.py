"""Real-PX4 flights read once for the tests: the log, SIH's truth and the figures (tools/flight_metrics)."""

from __future__ import annotations

import math

import numpy as np

from companion.flight.flightlog import CONTROL_INDEX, read_control
from companion.flight.sequence import Phase
from companion.flight.settings import CompanionConfig
from tools.flight_metrics import FlightLog, flight_figures, ground_level, read_tlog, settled_window

TOUCHDOWN_MAX = 0.5          # m/s by truth, the goal
RATE_CORRELATION_S = 1.3     # s, correlation time of EKF2's velocity error, which drives the slow rate activity


def assert_flew_the_mission(*results) -> None:
    """Figures of a flight that was aborted describe a part of the mission only: compare whole flights."""
    for r in results:
        assert r.flight.returncode == 0, "the flight did not complete; its figures are not the mission's\n" + \
            r.describe()


def rate_tolerance(window_s: float) -> float:
    """3 sigma of the ratio of two rate RMS values over ``window_s`` s each (module docstring)."""
    return 1.0 + 3.0 / math.sqrt(window_s / RATE_CORRELATION_S)


def assert_on_the_ground(height, velocity):
    """At rest, no higher than the take-off ground (by truth). SIH's ground stops a vehicle only while the
    net force points down, so a landing vehicle still braking may come to rest a little below it."""
    assert np.all(height < 0.1) and np.all(np.linalg.norm(velocity, axis=1) < 0.05), (height, velocity)


def landing_m_hat(flight) -> tuple[float, float, np.ndarray]:
    """(m_hat at the start of the descent, at the start of the crawl, m_hat of every landing record from the
    crawl's start on) of one flight's control records. The ground is the height the vehicle took off from
    (the sequence's anchor: the estimate when PX4 armed, the first record of the take-off)."""
    _, rows = read_control(flight.log_path)
    phase = rows[:, CONTROL_INDEX["phase"]].ravel()
    m_hat = rows[:, CONTROL_INDEX["m_hat"]].ravel()
    ref_z = rows[:, CONTROL_INDEX["pos_d"]][:, 2]
    ground_z = float(rows[np.flatnonzero(phase == Phase.TAKEOFF.code)[0], CONTROL_INDEX["pos"]][2])
    landing = np.flatnonzero((phase == Phase.LANDING.code) & np.isfinite(m_hat))
    assert landing.size, "no controller step in the landing"
    crawl = landing[ref_z[landing] >= ground_z - CompanionConfig().flight.land_crawl_height + 0.05]
    assert crawl.size, "the landing never crawled"
    return float(m_hat[landing[0]]), float(m_hat[crawl[0]]), m_hat[crawl]


class Result:
    """One flight with its log and figures read once."""

    def __init__(self, flight):
        self.flight = flight
        self.log: FlightLog | None = read_tlog(flight.log_path) if flight.log_path else None
        self.figures: dict = {}
        self.settled: dict = {}
        if self.log is not None and flight.truth is not None:
            self.figures = flight_figures(self.log, flight.truth, flight.spec.mission)
            win = settled_window(self.log)
            self.settled = flight_figures(self.log, flight.truth, flight.spec.mission, window=win) if win else {}

    def describe(self) -> str:
        f = self.flight
        again = f" (flown again; {f.reflown})" if f.reflown else ""
        return (f"{f.spec.label}: exit {f.returncode} {f.error}{again}\n" + f.stdout[-2500:] + f.stderr[-800:]
                + "\n" + "\n".join(f.px4_log.splitlines()[-15:]))

    def rate_figures(self) -> dict:
        """Rate figures over the mission phase; for the step of paper_stabilize, once it has been flown."""
        return self.settled if self.flight.spec.mission == "paper_stabilize" else self.figures




def assert_completed_disarmed_on_the_ground(r: Result) -> None:
    """Exit 0 through every phase of a mission, PX4's last heartbeat disarmed, and at rest on the take-off
    ground by truth after it disarmed."""
    assert r.flight.returncode == 0, r.describe()
    for event in ("connected", "streaming", "offboard", "armed", "landing", "landed", "disarmed"):
        assert f"phase: {event}" in r.flight.stdout, r.describe()
    assert not r.log.hb_base_mode[-1] & 128                    # PX4's last heartbeat: disarmed
    truth = r.flight.truth
    ground = ground_level(r.log, truth)
    after = truth.time >= r.log.hb_wall[np.nonzero(r.log.hb_base_mode & 128)[0][-1]]
    assert after.any()
    assert_on_the_ground(ground - truth.position[after, 2], truth.velocity[after])
