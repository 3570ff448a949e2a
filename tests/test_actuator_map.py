"""PX4's normalised torque and thrust against SIH's quadrotor physics (companion/control/actuator_map.py).

SIH quad: four rotors of T_max = 5 N at lateral/longitudinal offsets L = 0.2 m, drag torque Q_max = 0.1 N m.
PX4 spreads unit roll torque as +-sqrt(1/2) over the four rotors, unit yaw as +-1 and unit collective as 1 each.
"""

import json
import lzma
import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from companion.control.actuator_map import (
    PARAMETERS,
    SIH_QUADX,
    Rotor,
    actuator_map_from_parameters,
    normalised_allocation,
    rotor_effectiveness,
)
from tools import px4_sitl

T_MAX, Q_MAX, L = 5.0, 0.1, 0.2
MAP = actuator_map_from_parameters(SIH_QUADX)


def test_unit_normalised_torque_in_newton_metres():
    # Roll 1: rotors 1, 2 (left, y < 0) +sqrt(1/2), rotors 0, 3 -sqrt(1/2); each gives L T_max per unit.
    roll = 4 * math.sqrt(0.5) * L * T_MAX
    yaw = 4 * 1.0 * Q_MAX
    assert np.allclose(MAP.torque_gain, np.diag([roll, roll, yaw]), atol=1e-12)
    assert np.allclose(MAP.normalised_to_torque([1, 0, 0]), [2.8284271, 0, 0])
    assert MAP.thrust_max == pytest.approx(4 * T_MAX)


def test_hover_fraction_and_torque_limits_of_the_1kg_quad():
    assert MAP.hover_fraction(1.0) == pytest.approx(9.81 / 20.0)
    # Two rotors at full thrust and two off: 2 L T_max about x and y, 2 Q_max about z.
    assert np.allclose(MAP.max_torque(), [2 * L * T_MAX, 2 * L * T_MAX, 2 * Q_MAX])
    c = 9.81 / 20.0
    assert np.allclose(MAP.max_torque(c), [4 * c * L * T_MAX, 4 * c * L * T_MAX, 4 * c * Q_MAX])


@pytest.mark.parametrize("tau", [(0.3, -0.2, 0.05), (-0.9, 0.4, -0.03), (0.0, 0.0, 0.15)])
def test_round_trips(tau):
    u = MAP.torque_to_normalised(tau)
    assert np.allclose(MAP.normalised_to_torque(u), tau)
    for thrust in (0.0, 4.0, 9.81, 20.0):
        assert MAP.normalised_to_thrust(MAP.thrust_to_normalised(thrust)) == pytest.approx(thrust)
    thrust, torque = MAP.wrench_from_motors(MAP.motor_commands(u, MAP.thrust_to_normalised(9.81)))
    assert thrust == pytest.approx(9.81) and np.allclose(torque, tau)


def test_axis_signs_follow_frd_and_the_rotor_layout():
    # +roll (right wing down) speeds up the left rotors 1 and 2 (PY = -1).
    u = MAP.motor_commands([0.1, 0, 0], 0.5)
    assert u[1] > 0.5 and u[2] > 0.5 and u[0] < 0.5 and u[3] < 0.5
    # +pitch (nose up) speeds up the front rotors 0 and 2 (PX = +1).
    u = MAP.motor_commands([0, 0.1, 0], 0.5)
    assert u[0] > 0.5 and u[2] > 0.5 and u[1] < 0.5 and u[3] < 0.5
    # +yaw (nose right) speeds up rotors 0 and 1, KM > 0: their drag torque turns the body clockwise from above.
    u = MAP.motor_commands([0, 0, 0.1], 0.5)
    assert u[0] > 0.5 and u[1] > 0.5 and u[2] < 0.5 and u[3] < 0.5
    # Effectiveness: rotor 0 at (+1, +1) pushing up (-z) makes -roll and +pitch; KM 0.05 gives +yaw.
    b = rotor_effectiveness([Rotor((1.0, 1.0, 0.0), (0.0, 0.0, -1.0), 6.5, 0.05)])
    assert np.allclose(b[:, 0], [-6.5, 6.5, 6.5 * 0.05, 0, 0, -6.5])


def test_allocation_normalisation_is_independent_of_ct_and_arm_scale():
    layout = ((1, 1, .05), (-1, -1, .05), (1, -1, -.05), (-1, 1, -.05))
    base = normalised_allocation(rotor_effectiveness([Rotor((x, y, 0.0), moment_ratio=km) for x, y, km in layout]))
    scaled = normalised_allocation(rotor_effectiveness(
        [Rotor((.2 * x, .2 * y, 0.0), thrust_coef=12.0, moment_ratio=km) for x, y, km in layout]))
    assert np.allclose(base, scaled)
    assert np.allclose(np.abs(base[:, :3]), [[math.sqrt(0.5), math.sqrt(0.5), 1.0]] * 4)


def test_clipping_and_desaturation_match_px4_airmode_off():
    c = 9.81 / 20.0
    # Roll 1 needs +-0.707 about c = 0.49: roll gives way until the rotors sit at 0 and 2c, the collective kept.
    u = MAP.motor_commands([1.0, 0, 0], c)
    assert np.allclose(u, [0, 2 * c, 2 * c, 0])
    thrust, torque = MAP.wrench_from_motors(u)
    assert thrust == pytest.approx(9.81) and torque[0] == pytest.approx(MAP.max_torque(c)[0])
    # Yaw at high collective: yaw may reach 15 % above full, then the collective drops to fit it.
    u = MAP.motor_commands([0, 0, 0.3], 0.9)
    assert np.allclose(u, [1.0, 1.0, 0.5, 0.5])
    assert np.all((MAP.motor_commands([3.0, -2.0, 1.0], 0.8) >= 0) & (MAP.motor_commands([3.0, -2.0, 1.0], 0.8) <= 1))
    # Roll/pitch keep priority over yaw at hover: yaw gives way, roll, pitch and the collective are kept.
    thrust, torque = MAP.wrench_from_motors(MAP.motor_commands(MAP.torque_to_normalised([-1.2, 0.4, -0.1]), c))
    assert thrust == pytest.approx(9.81) and np.allclose(torque[:2], [-1.2, 0.4]) and -0.1 < torque[2] < 0.0
    assert MAP.thrust_to_normalised(-3.0) == 0.0 and MAP.thrust_to_normalised(50.0) == 1.0


@pytest.mark.parametrize("change, word", [
    ({"SIH_T_MAX": 0.0}, "SIH_T_MAX"), ({"CA_ROTOR_COUNT": 6}, "CA_ROTOR_COUNT"), ({"CA_AIRFRAME": 1}, "CA_AIRFRAME"),
    ({"CA_ROTOR2_CT": -1.0}, "CA_ROTOR2_CT"), ({"SIH_Q_MAX": "x"}, "SIH_Q_MAX"), ({"SIH_L_ROLL": float("nan")},
                                                                                  "SIH_L_ROLL"),
    ({"CA_ROTOR1_AX": 1.0}, "CA_ROTOR1_AZ"), ({"THR_MDL_FAC": 0.3}, "THR_MDL_FAC"), ({"MC_AIRMODE": 1}, "MC_AIRMODE"),
    ({"SIH_VEHICLE_TYPE": 1}, "SIH_VEHICLE_TYPE")])
def test_bad_parameters_give_one_line_naming_the_parameter(change, word):
    with pytest.raises(ValueError) as info:
        actuator_map_from_parameters({**SIH_QUADX, **change})
    assert word in str(info.value) and "\n" not in str(info.value)


def test_missing_parameter_is_named():
    params = dict(SIH_QUADX)
    del params["CA_ROTOR3_KM"]
    with pytest.raises(ValueError, match="CA_ROTOR3_KM missing"):
        actuator_map_from_parameters(params)


def test_degenerate_geometry_is_refused():
    flat = {**SIH_QUADX, **{f"CA_ROTOR{i}_PY": 0.0 for i in range(4)}}
    with pytest.raises(ValueError, match="independent torques"):
        actuator_map_from_parameters(flat)


def _px4_parameters(build: str) -> dict:
    """PX4's values for sihsim_quadx in ``build``: parameter defaults, then the airframe's set-default lines."""
    root = subprocess.run([str(px4_sitl.px4_sitl_script()), "root", "-b", build], capture_output=True, text=True,
                          check=True, timeout=300).stdout.strip().splitlines()[-1]
    etc = Path(root) / "etc"
    defaults = json.load(lzma.open(etc / "extras" / "parameters.json.xz"))
    rows = [p for g in defaults["parameters"] for p in ([g] if "name" in g else g["parameters"])]
    values = {p["name"]: p.get("default") for p in rows}
    frame = next((etc / "init.d-posix" / "airframes").glob("*_sihsim_quadx")).read_text()
    for name, value in re.findall(r"^param set(?:-default)?\s+(\S+)\s+(\S+)", frame, re.M):
        values[name] = float(value)
    return {name: values[name] for name in PARAMETERS if name in values}


@pytest.mark.parametrize("build", px4_sitl.BUILDS)
def test_the_real_builds_parameters_give_the_same_map(build):
    missing = px4_sitl.build_missing(build)
    if missing:
        pytest.skip(missing)
    real = actuator_map_from_parameters(_px4_parameters(build))
    assert np.allclose(real.gain, MAP.gain) and np.allclose(real.allocation, MAP.allocation)
