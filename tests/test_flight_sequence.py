"""companion.flight.sequence: the flight state machine, flown with a fake vehicle and clock (flight_sim.Sim),
and the landing it appends to every mission."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flight_sim import Sim

from companion.control.state import VehicleState
from companion.control.trajectory import Crawl
from companion.flight.mission import load_mission
from companion.flight.sequence import PHASES, ActionKind, Phase, mission_trajectory
from companion.flight.settings import CompanionConfig


def test_nominal_sequence_completes_with_exit_0():
    sim = Sim()
    assert sim.run_until_done() == 0
    assert sim.events() == ["streaming", "offboard", "armed", "takeoff", "mission", "landing", "landed",
                            "disarmed"]
    assert not sim.status.armed and not sim.seq.streaming


def test_reference_is_anchored_at_the_vehicle():
    sim = Sim(start=(3.0, -2.0, 0.1))
    sim.run_until(Phase.TAKEOFF)
    ref0 = sim.seq.reference(sim.t)
    # The reference's origin (not the paper's offset start point) is put under the vehicle.
    assert ref0.position == pytest.approx([3.0, -2.0, 0.1])
    assert sim.seq.ground_z == pytest.approx(0.1)


def test_streams_before_requesting_offboard():
    sim = Sim()
    sim.start()
    t_start = sim.t
    while not any(a.kind is ActionKind.COMMAND and a.value == "offboard" for a in sim.actions):
        assert sim.seq.streaming
        sim.step()
    assert sim.t - t_start >= sim.cfg.flight.stream_before - 1e-9


def test_mission_without_landing_gets_one(tmp_path):
    path = tmp_path / "hover.toml"
    path.write_text('name = "hover"\n[[segments]]\ntype = "takeoff"\nheight = 3.0\nduration = 4.0\n'
                    '[[segments]]\ntype = "hover"\nduration = 2.0\n')
    mission = load_mission(path)
    flight = CompanionConfig().flight
    traj = mission_trajectory(mission, flight)
    assert traj.phase_at(traj.duration - 1.0) == "landing"
    assert traj.sample(traj.duration).position[2] == pytest.approx(flight.land_crawl_depth)
    sim = Sim(mission=str(path), start=(0.0, 0.0, 0.0))
    assert sim.run_until_done() == 0


# -- landing ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mission", ["paper_takeoff_hover_land", "circle", "figure8", "paper_stabilize"])
def test_final_descent_crawls_through_the_estimated_ground(mission):
    """Below the crawl height the reference descends at the crawl speed, and goes on below the ground."""
    flight = CompanionConfig().flight
    m = load_mission(mission)
    traj = mission_trajectory(m, flight)
    t = np.linspace(0.0, traj.duration, 20001)
    pos, _ = traj.sample_many(t)
    z, vz = pos[:, 0, 2], pos[:, 1, 2]
    low = (z > m.ground_height - flight.land_crawl_height + 1e-6) & (t > 1.0)   # below the crawl height, landing
    assert low.any() and np.max(vz[low]) <= flight.land_crawl_speed + 1e-9
    assert z[-1] == pytest.approx(m.ground_height + flight.land_crawl_depth)
    assert traj.phase_at(traj.duration) == "landing"


@pytest.mark.parametrize("ground_bias", [0.0, 0.6, -0.6])
def test_touchdown_on_contact_wherever_the_ground_is(ground_bias):
    """The real ground 0.6 m below or above the estimated one (a GPS-grade EKF): the vehicle meets it at
    the crawl speed, touch-down is declared on contact, thrust is cut, and the flight ends disarmed."""
    sim = Sim()
    sim.run_until(Phase.MISSION)
    sim.ground += ground_bias                      # the estimate drifts in flight
    sim.run_until(Phase.LANDED)
    assert sim.seq.phase == "landed"
    assert sim.contact_speed is not None and sim.contact_speed <= sim.cfg.flight.land_crawl_speed + 1e-9
    assert sim.pos[2] == pytest.approx(sim.ground)
    assert sim.run_until_done() == 0 and not sim.status.armed
    assert sim.events()[-2:] == ["landed", "disarmed"]


def test_crawl_starts_where_a_lagging_vehicle_is():
    """A vehicle 0.3 m behind the descent when the crawl begins: the crawl starts at the vehicle, so the
    controller need not catch up (faster than the crawl) towards the ground."""
    sim = Sim()
    sim.run_until(Phase.LANDING)
    flight = sim.cfg.flight
    while sim.seq.reference(sim.t).position[2] < sim.seq.ground_z - flight.land_crawl_height - 0.05:
        sim.step()
    sim.follow = False
    sim.pos[2] -= 0.3                                # the vehicle lags 0.3 m above the reference
    sim.vel[:] = 0.0
    for _ in range(1000):
        if isinstance(sim.seq.trajectory.segments[-1], Crawl):
            break
        sim.step()
    crawl = sim.seq.trajectory.segments[-1]
    assert isinstance(crawl, Crawl), "the crawl was not started afresh"
    assert crawl.start[2] == pytest.approx(sim.pos[2]) and crawl.speed == flight.land_crawl_speed
    assert sim.seq.reference(sim.t).position[2] == pytest.approx(sim.pos[2], abs=0.01)


def test_px4_land_detector_ends_the_descent():
    sim = Sim()
    sim.run_until(Phase.LANDING)
    sim.step()
    assert sim.seq.phase == "landing"
    sim.status.landed_state = 1                   # PX4: ON_GROUND
    sim.step()
    assert sim.seq.phase == "landed"


def _hover_in_the_crawl(sim, height=0.8):
    """Fly to the crawl, then stop following: the vehicle hovers at ``height`` by the estimate."""
    sim.run_until(Phase.LANDING)
    while sim.seq.height() > height:
        sim.step()
    sim.follow = False
    sim.vel[:] = 0.0


def test_hovering_vehicle_with_a_sinking_reference_is_not_landed():
    """A GPS-grade EKF can read 0.3 m/s of descent while the vehicle hovers: the reference runs away below
    it, but at hover thrust the ground does not carry it, so no touch-down is declared."""
    sim = Sim()
    _hover_in_the_crawl(sim)
    sim.seq.thrust = sim.hover_thrust
    t_end = sim.t + 5.0
    while sim.t < t_end:
        sim.step()
    assert sim.seq.phase == "landing" and "landed" not in sim.events()


def test_false_contact_in_the_air_resumes_then_hands_over_to_px4_land():
    """Stopped in the air above the crawling reference with low thrust: touch-down is declared, but the
    vehicle falls during the thrust cut; the descent resumes, and after repeated false contacts PX4 Land
    takes over."""
    sim = Sim()
    _hover_in_the_crawl(sim)
    sim.seq.thrust = 0.3 * sim.hover_thrust
    while sim.seq.phase == "landing":
        sim.step()
    assert sim.seq.phase == "landed"
    sim.vel[2] = 1.0                                # falling: there was no ground
    sim.step()
    assert sim.seq.phase == "landing" and sim.seq.streaming
    assert any(a.kind is ActionKind.WARN and "not on the ground" in a.value for a in sim.actions)
    for _ in range(2):
        sim.vel[2] = 0.0
        sim.seq.thrust = sim.hover_thrust           # following the new crawl ...
        for _ in range(10):
            sim.step()
        sim.seq.thrust = 0.3 * sim.hover_thrust     # ... then held up again
        while sim.seq.phase == "landing":
            sim.step()
        sim.vel[2] = 1.0
        sim.step()
    assert sim.seq.phase == "aborting" and [a.value for a in sim.actions if a.kind is ActionKind.COMMAND][-1] == "land"


def test_ground_far_below_the_crawl_is_probed_then_handed_to_px4_land():
    """The real ground 3 m below the estimated one: at the end of the crawl the thrust cut probes for the
    ground, the vehicle falls, the descent resumes; after repeated false contacts PX4 Land takes over."""
    sim = Sim()
    sim.run_until(Phase.MISSION)
    sim.ground += 3.0
    while sim.seq.phase not in ("aborting", "done"):
        sim.step()
        if sim.seq.phase == "landed" and sim.pos[2] < sim.ground:
            sim.vel[2] = 1.0                          # no ground under the cut: it falls
    assert sim.seq.phase == "aborting" and sim.seq.reason.startswith("touch-down not confirmed")
    assert sim.status.mode == "AUTO.LAND"
    assert sum("not on the ground" in a.value for a in sim.actions if a.kind is ActionKind.WARN) == 2


# -- overrides and aborts ------------------------------------------------------------------------------
def test_override_yields_and_exits_1():
    sim = Sim()
    sim.run_until(Phase.MISSION)
    sim.status.main_mode, sim.status.mode = 3, "POSCTL"
    acts = sim.seq.on_heartbeat(sim.now)
    assert sim.seq.exit_code == 1 and not sim.seq.streaming
    assert not any(a.kind is ActionKind.COMMAND for a in acts)


def test_stale_telemetry_commands_hold_high_and_land_low():
    for height, expected in ((4.0, "hold"), (0.3, "land")):
        sim = Sim()
        sim.start()
        while sim.seq.height() < height:
            sim.step()
        acts = sim.seq.tick(sim.now + sim.cfg.telemetry.stale_timeout + 0.01)
        assert not sim.seq.streaming and sim.seq.phase == "aborting"
        assert [a.value for a in acts if a.kind is ActionKind.COMMAND] == [expected]
        sim.apply(expected)
        assert sim.seq.exit_code == 1


def test_geofence_lands_under_control():
    sim = Sim()
    sim.run_until(Phase.MISSION)
    sim.follow = False
    sim.pos = sim.pos + np.array([40.0, 0.0, 0.0])
    sim.step()
    assert sim.seq.phase == "landing" and sim.seq.streaming
    sim.follow = True
    while sim.seq.exit_code is None:
        sim.step()
    assert sim.seq.exit_code == 1 and sim.events()[-2:] == ["landed", "disarmed"]


def test_first_interrupt_lands_second_commands_px4_land():
    sim = Sim()
    sim.run_until(Phase.MISSION)
    height = sim.seq.height()
    acts = sim.seq.interrupt(sim.now)
    assert sim.seq.phase == "landing" and sim.seq.streaming and not any(a.kind is ActionKind.COMMAND for a in acts)
    sim.step()
    assert sim.seq.reference(sim.t).position[2] == pytest.approx(-height, abs=0.01)
    acts = sim.seq.interrupt(sim.now)
    assert [a.value for a in acts if a.kind is ActionKind.COMMAND] == ["land"]
    assert sim.seq.exit_code == 1 and not sim.seq.streaming


def test_interrupt_then_landing_ends_with_exit_1():
    sim = Sim()
    sim.run_until(Phase.MISSION)
    sim.seq.interrupt(sim.now)
    while sim.seq.exit_code is None:
        sim.step()
    assert sim.seq.exit_code == 1 and not sim.status.armed


def test_unexpected_disarm_in_flight_exits_1():
    sim = Sim()
    sim.run_until(Phase.TAKEOFF)
    sim.status.armed = False
    sim.seq.on_heartbeat(sim.now)
    assert sim.seq.exit_code == 1


def test_arming_refused_gives_up():
    sim = Sim()
    sim.apply = lambda name: None if name == "arm" else Sim.apply(sim, name)
    assert sim.run_until_done(limit=100.0) == 1
    assert sim.seq.reason == "arming not confirmed" and not sim.seq.streaming


def test_a_refused_disarm_after_the_touch_down_hands_over_to_px4_land():
    """PX4 refuses the disarm (its land detector disagrees): after disarm_timeout PX4 Land takes the landed vehicle,
    which PX4 then disarms; never OFFBOARD left without setpoints, whose failsafe on current PX4 is Return."""
    sim = Sim()
    refusing = True
    sim.apply = lambda name: None if name == "disarm" and refusing else Sim.apply(sim, name)
    sim.run_until(Phase.DISARMING)
    t_refused = sim.t
    while sim.seq.phase == "disarming":
        sim.step()
    assert sim.t - t_refused >= sim.cfg.flight.disarm_timeout
    assert sim.seq.phase == "aborting" and not sim.seq.streaming
    assert [a.value for a in sim.actions if a.kind is ActionKind.COMMAND][-1] == "land"
    assert sim.status.mode == "AUTO.LAND" and sim.seq.exit_code is None
    refusing = False
    Sim.apply(sim, "disarm")                        # PX4's land detector agrees, and Land disarms the vehicle
    assert sim.seq.exit_code == 1 and sim.events()[-1] == "disarmed"
    assert "did not disarm" in sim.seq.reason


def test_tilt_beyond_limit_hands_over_to_px4_land():
    sim = Sim()
    sim.run_until(Phase.MISSION)
    tilted = VehicleState(sim.pos, sim.vel, np.array([math.tan(math.radians(70) / 4), 0.0, 0.0]), np.zeros(3))
    acts = sim.seq.on_state(sim.t + 0.01, tilted, sim.now)
    assert [a.value for a in acts if a.kind is ActionKind.COMMAND] == ["land"] and not sim.seq.streaming


def test_a_nominal_flight_logs_increasing_phase_codes():
    """The log's phase codes (sequence.Phase.code) follow the order a flight goes through its phases."""
    sim = Sim()
    codes = []
    sim.start()
    while sim.seq.exit_code is None and sim.t < 200.0:
        sim.step()
        codes.append(sim.seq.phase.code)
    visited = [c for i, c in enumerate(codes) if i == 0 or c != codes[i - 1]]
    assert visited == sorted(visited) and len(visited) >= 7
    assert [PHASES[c] for c in visited][-1] == "done" and len(set(PHASES)) == len(PHASES)
