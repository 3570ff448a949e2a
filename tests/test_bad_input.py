"""Bad input at load time: configurations give one line naming the file, the key and the allowed range
(missions: tests/test_trajectory.py); vehicle-specific values must be given; a dry run sends nothing
that changes the vehicle; a failed connect leaves no log; the values in effect are printed at start."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from companion import config
from companion.config import ConfigError
from companion.flight import cli
from companion.flight.mission import load_mission
from companion.flight.settings import load_settings
from sitl_mock.physics.vehicle import load_vehicle

REPO = Path(__file__).resolve().parent.parent


def test_unknown_mission_and_vehicle_names_list_the_shipped_ones():
    with pytest.raises(ConfigError) as err:
        load_mission("no_such_mission")
    assert "no mission named 'no_such_mission'" in str(err.value)
    for name in ("circle", "figure8", "paper_stabilize", "paper_takeoff_hover_land", "waypoints"):
        assert name in str(err.value)
    with pytest.raises(ConfigError, match="no vehicle named 'tank'.*default, paper"):
        load_vehicle("tank")


@pytest.mark.parametrize("table, key", [
    ("[thrust_model]", "thrust_model"), ("[geofence]", "geofence"), ("[limits]", "limits")])
def test_a_missing_vehicle_table_is_an_error(companion_toml, table, key):
    text = (REPO / "config" / "companion.toml").read_text()
    start = text.index(table)
    end = text.index("\n[", start + 1)
    path = companion_toml(replace=((text[start:end], ""),))
    with pytest.raises(ConfigError) as err:
        load_settings(path)
    assert f"{path}: {key}: required table is missing" in str(err.value)


@pytest.mark.parametrize("line, key", [
    ("thrust_max = 20.0 ", "thrust_model.thrust_max"), ('model = "linear"', "thrust_model.model"),
    ("max = [30.0, 30.0, 2.0]", "geofence.max"), ('action = "land"', "geofence.action"),
    ("enabled = true", "geofence.enabled"), ("tilt_abort_deg = 60.0", "limits.tilt_abort_deg"),
    ("rate_max_deg_s = [220.0, 220.0, 200.0]", "limits.rate_max_deg_s"),
])
def test_a_missing_vehicle_value_is_an_error(companion_toml, line, key):
    path = companion_toml(replace=((line, "# removed"),))
    with pytest.raises(ConfigError) as err:
        load_settings(path)
    assert f"{key}: required key is missing" in str(err.value) and str(path) in str(err.value)


def test_msmc_thrust_limit_follows_the_thrust_model(companion_toml):
    _, gains = load_settings(companion_toml(replace=(("thrust_max = 20.0 ", "thrust_max = 32.0 "),)))
    assert gains.thrust_max == 32.0
    _, gains = load_settings(companion_toml(replace=(("thrust_max = 20.0 ", "thrust_max = 32.0 "),),
                                            msmc="thrust_max = 30.0\n"))
    assert gains.thrust_max == 30.0


def test_the_torque_level_changes_only_the_keys_of_its_table(companion_toml):
    """[msmc_torque] replaces its keys of the gains when the companion closes the torque level, nothing else,
    and never at the rate level; its errors name its table."""
    import dataclasses
    import tomllib
    path = companion_toml(flight_gains=True)
    table = tomllib.loads(path.read_text())["msmc_torque"]
    assert table, "config/companion.toml has no [msmc_torque] keys"
    _, rates = load_settings(path)
    _, torque = load_settings(path, control="torque")
    assert dataclasses.replace(rates, **table) == torque
    assert all(getattr(rates, key) != value for key, value in table.items())
    for old, new, message in (("phi = 0.25 ", "phi = -1.0 ", "msmc_torque.phi: must be in"),
                              ("k4 = 0.2 ", "k_4 = 0.2 ", "msmc_torque: unknown key 'k_4'")):
        bad = companion_toml(flight_gains=True, replace=((old, new),))
        with pytest.raises(ConfigError) as err:
            load_settings(bad, control="torque")
        assert str(bad) in str(err.value) and message in str(err.value)
    with pytest.raises(ConfigError, match="control level must be one of rates, torque"):
        load_settings(path, control="thrust")


def test_controller_file_errors_name_the_controller_file(tmp_path, companion_toml):
    controller = tmp_path / "controller.toml"
    controller.write_text((REPO / "config" / "controller.toml").read_text().replace("k1 = 1.5 ", "k1 = -1.0 "))
    overlay = companion_toml(msmc="mass_initial = 0.8\n")
    with pytest.raises(ConfigError) as err:
        load_settings(overlay, controller_path=controller)
    assert str(err.value).startswith(f"{controller}: msmc.k1: must be in [0.01, 50]")
    with pytest.raises(ConfigError) as err:           # what the overlay breaks is the overlay's
        load_settings(companion_toml(msmc="mass_initial = 50.0\n"))
    assert "companion_" in str(err.value) and "mass_range: must contain mass_initial=50" in str(err.value)


def test_bad_cascade_table_is_one_line_not_a_traceback(tmp_path, monkeypatch, capsys):
    shipped = config.CONFIG_DIR
    bad = tmp_path / "config"
    bad.mkdir()
    (bad / "controller.toml").write_text((shipped / "controller.toml").read_text().replace(
        "xy_p = 1.5 ", "xy_p = 'fast' "))
    mission = str(shipped / "missions" / "circle.toml")
    monkeypatch.setattr(config, "CONFIG_DIR", bad)
    code = cli.main(["--connect", "udpout:127.0.0.1:9", "--controller", "cascade", "--mission", mission,
                     "--log-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"{bad / 'controller.toml'}: cascade.xy_p: expected a number" in err


def test_failed_connect_leaves_no_log(tmp_path):
    logs = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "-m", "companion.flight.cli", "--connect", str(tmp_path / "ttyNONE"),
                           "--log-dir", str(logs), "--yes"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "cannot open" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert not logs.exists() or not any(logs.iterdir())


def test_dry_run_changes_nothing_on_the_vehicle_and_prints_the_values_in_effect(tmp_path, mock_factory):
    mock = mock_factory("--speed", "2", "--quiet", instance=21)
    proc = subprocess.run([sys.executable, "-m", "companion.flight.cli",
                           "--connect", f"udpout:127.0.0.1:{mock.mock_onboard_port}",
                           "--dry-run", "--log-dir", str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "dry run: checks passed" in proc.stdout
    assert "thrust model linear, thrust_max 20 N" in proc.stdout
    assert "geofence min [-30.0, -30.0, -30.0] max [30.0, 30.0, 2.0] m NED" in proc.stdout
    assert "controller msmc: m_hat0 1 kg" in proc.stdout
    (log,) = tmp_path.glob("*.tlog")
    mlog = mavutil.mavlink_connection(str(log), dialect="common")
    sent = []
    while (m := mlog.recv_msg()) is not None:
        if m.get_type() != "BAD_DATA" and m.get_srcComponent() == 191:
            sent.append(m.get_type())
    assert "HEARTBEAT" in sent
    assert not {"COMMAND_LONG", "COMMAND_INT", "SET_ATTITUDE_TARGET", "PARAM_SET", "SET_MODE"} & set(sent)


def test_a_gains_overlay_with_an_unknown_table_is_an_error(tmp_path):
    from companion.flight.controllers import make_controller
    path = tmp_path / "gains.toml"
    path.write_text("[cascde]\nxy_p = 100.0\n")
    with pytest.raises(ConfigError, match=r"gains.toml: unknown table \[cascde\]"):
        make_controller("cascade", path)
    make_controller("msmc", REPO / "config" / "companion.toml")       # a companion file is a valid overlay


def test_a_vehicle_file_must_give_its_body(tmp_path):
    text = (REPO / "config" / "vehicles" / "default.toml").read_text()
    start = text.index("[body]")
    path = tmp_path / "vehicle.toml"
    path.write_text(text[:start] + text[text.index("\n[", start + 1):])
    with pytest.raises(ConfigError, match="body: required table is missing"):
        load_vehicle(path)


def test_an_unknown_top_level_key_names_the_file_once(tmp_path):
    path = tmp_path / "companion.toml"
    path.write_text("foo = 1\n" + (REPO / "config" / "companion.toml").read_text())
    with pytest.raises(ConfigError) as err:
        load_settings(path)
    assert f"{path}: unknown key 'foo'" in str(err.value) and "::" not in str(err.value)


def test_an_empty_log_dir_is_refused(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "companion.flight.cli", "--connect", "udpin:127.0.0.1:0", "--dry-run",
                           "--log-dir", ""], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--log-dir: expected a folder name" in proc.stderr, proc.stderr
    assert not list(tmp_path.glob("*.tlog"))


def test_empty_file_and_preset_names_are_refused_by_name_not_taken_for_the_folder():
    """An empty --config, --vehicle or --mission was read as the current folder ('.')."""
    with pytest.raises(ConfigError, match="^empty path"):
        load_settings("")
    with pytest.raises(ConfigError, match="^empty name, expected a vehicle name"):
        load_vehicle("")
    with pytest.raises(ConfigError, match="^empty name, expected a mission name"):
        load_mission(" ")



@pytest.mark.parametrize("program, option", [("companion.flight.cli", "--config"),
                                             ("companion.flight.cli", "--mission"), ("sitl_mock", "--vehicle")])
def test_an_empty_file_or_name_option_is_refused_by_its_name(tmp_path, program, option):
    proc = subprocess.run([sys.executable, "-m", program, "--connect", "udpout:127.0.0.1:9", option, ""]
                          if program == "companion.flight.cli" else [sys.executable, "-m", program, option, ""],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert f"argument {option}: empty, expected a name or a TOML file" in proc.stderr


@pytest.mark.parametrize("program", [["companion.flight.cli", "--connect", "/dev/ttyS0"],
                                     ["companion.mocap.cli", "run", "--connect", "/dev/ttyS0",
                                      "--source", "udp:127.0.0.1:5005"]])
def test_a_baud_rate_out_of_range_is_one_line(tmp_path, program):
    proc = subprocess.run([sys.executable, "-m", *program, "--baud", "-5"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "--baud: must be in [50, 1e+07] bit/s, got '-5'" in proc.stderr


def test_a_live_stream_that_cannot_send_says_so_once_and_stops():
    from companion.flight.flightlog import ControlRecord
    from companion.flight.live import LiveStream
    said = []
    live = LiveStream(("255.255.255.255", 9), said.append)          # broadcast without SO_BROADCAST: EACCES
    try:
        for _ in range(3):
            live.send(0.0, "mission", ControlRecord(), True, 0.0)
    finally:
        live.close()
    assert len(said) == 1 and "--live-udp 255.255.255.255:9" in said[0] and live.stopped


def test_log2csv_refuses_random_bytes(tmp_path):
    log = tmp_path / "noise.tlog"
    log.write_bytes(np.random.default_rng(7).integers(0, 256, 200_000, dtype=np.uint8).tobytes())
    proc = subprocess.run([sys.executable, "-m", "companion.analysis.log2csv", str(log),
                           "--out", str(tmp_path / "csv")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no MAVLink messages in it" in proc.stderr, proc.stdout + proc.stderr


def test_a_plant_rate_that_is_no_multiple_of_the_controller_rate_is_refused(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sitl_mock.runs.simulate", "--controller-rate", "250",
                           "--plant-rate", "333", "--out", str(tmp_path), "--no-plots", "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "whole multiple of --controller-rate" in proc.stderr, proc.stderr


def test_a_baseline_table_in_a_companion_file_says_where_its_gains_live(tmp_path):
    path = tmp_path / "companion.toml"
    path.write_text("[cascade]\nxy_p = 1.0\n" + (REPO / "config" / "companion.toml").read_text())
    with pytest.raises(ConfigError, match=r"\[cascade\]: a companion file overlays only \[msmc\]"):
        load_settings(path)


@pytest.mark.parametrize("argv, line", [
    (["--companion-args", "--connect udpin:127.0.0.1:5"], "--companion-args: --connect is set by companion-fly-mock"),
    (["--companion-args=--yes --log-dir=elsewhere"], "--companion-args: --log-dir is set by companion-fly-mock"),
    (["--out", "/proc/no_such_folder"], "--out '/proc/no_such_folder': cannot write there"),
])
def test_fly_mock_refuses_what_it_would_ignore_or_find_out_late(tmp_path, argv, line):
    """Before, a --connect in --companion-args was overridden without a word, and an unwritable --out
    failed after the flight."""
    proc = subprocess.run([sys.executable, "-m", "sitl_mock.runs.fly_mock", *argv], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and line in proc.stderr, proc.stderr
    assert "mock" not in proc.stdout          # nothing flew
