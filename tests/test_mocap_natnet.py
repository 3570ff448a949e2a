"""mocap-bridge on a mocap system through ``motioncapture``: the frames conversion, the source URLs, the
lost-body report, and end to end against the lab's NatNet server (tools/natnet_server.py) on loopback.

The end-to-end run: NatNetServer (in this process) plays a generated circle (1.5 m radius at 1.5 m, banked
and pitched, facing along the path) at 120 frames/s, multicast on loopback; ``mocap-bridge run --source
optitrack://127.0.0.1:PORT --body drone`` (a subprocess, through libmotioncapture's NatNet client) sends
ODOMETRY to a stand-in autopilot here. Noise is off, so every ODOMETRY must be one played frame through the
documented rotation (zup_yforward, flu) within float32's rounding: NatNet carries float32, the conversion
is a signed permutation (exact) for the position, and MAVLink's float32 rounds the attitude once more.
The body is untracked from 3 s to 4 s of the play: the stream stops with the last tracked frame, the loss
is reported within [tracking] lost_after_s (plus one frame and the bridge's poll), and it resumes after.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.config import ConfigError  # noqa: E402
from companion.control.mrp import euler_to_quat, quat_to_euler  # noqa: E402
from companion.mocap.bridge import Frames, FrameSettings, Pose, load_mocap_config, pose_from_enu  # noqa: E402
from companion.mocap.sources import MotionCaptureSource, SourceError, SourceSpec, parse_source  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
try:
    import motioncapture  # noqa: F401
    MISSING = None
except ImportError as exc:
    MISSING = f"motioncapture is not installable here ({exc}): no NatNet end-to-end test"
needs_motioncapture = pytest.mark.skipif(MISSING is not None, reason=MISSING or "")

FRAME_HZ = 120.0
LOST_AFTER_S = 0.2
UNTRACKED = (3.0, 4.0)            # s of the play during which the body is not tracked
PLAY_S = 5.5
POLL_S = 0.02                     # the bridge's main loop polls the lost-body check this often
SCHED_S = 0.15                    # loopback and scheduling (two cores, shared) between a send and its receipt
ATT_BOUND = 4 * 2.0 ** -23        # two float32 roundings of a unit quaternion (|dq| <= 2^-24 each), angle <= 2|dq|
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # the test's own oracle
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def frames(**kw) -> Frames:
    return Frames.from_settings(FrameSettings(**kw))


# -- frames ------------------------------------------------------------------------------------
def test_zup_yforward_flu_is_the_documented_rotation():
    f = frames(world_to_ned="zup_yforward", body_to_frd="flu")
    rng = np.random.default_rng(4)
    for _ in range(20):
        p, q = rng.normal(size=3), rng.normal(size=4)
        q /= np.linalg.norm(q)
        pose = f.to_ned(1.0, p, q)
        assert np.array_equal(pose.position, [p[1], p[0], -p[2]])
        want = ENU_TO_NED @ Rotation.from_quat([*q[1:], q[0]]).as_matrix() @ FLU_TO_FRD.T
        got = Rotation.from_quat([*pose.q[1:], pose.q[0]]).as_matrix()
        assert np.abs(got - want).max() < 1e-12 and pose.q[0] >= 0
        assert np.allclose(pose_from_enu(1.0, p, q).q, pose.q, atol=1e-12)


def test_a_body_facing_the_mocaps_y_axis_heads_north_and_banks_as_flown():
    f = frames()                       # the shipped default: zup_yforward, flu
    # An FLU body yawed +90 deg about z-up (its nose on the mocap's y, north), rolled +10 deg about its forward
    # axis (left wing up, right wing down): in FRD that is roll +10 deg at yaw 0.
    q = euler_to_quat(math.radians(10.0), 0.0, math.pi / 2)
    roll, pitch, yaw = quat_to_euler(f.to_ned(0.0, np.zeros(3), q).q)
    assert (roll, pitch, yaw) == pytest.approx((math.radians(10.0), 0.0, 0.0), abs=1e-12)


def test_zup_xforward_and_quaternion_conventions():
    p = np.array([1.0, 2.0, 3.0])
    assert np.array_equal(frames(world_to_ned="zup_xforward").to_ned(0.0, p, [1, 0, 0, 0]).position, [1, -2, -3])
    assert np.array_equal(frames(world_to_ned="ned", body_to_frd="frd").to_ned(0.0, p, [1, 0, 0, 0]).position, p)
    # The same as zup_yforward, spelled as a quaternion (180 deg about (1, 1, 0) / sqrt 2).
    h = math.sqrt(0.5)
    custom = frames(world_to_ned="quaternion", world_quaternion=(0.0, h, h, 0.0), body_to_frd="quaternion",
                    body_quaternion=(0.0, 1.0, 0.0, 0.0))
    q = euler_to_quat(0.1, -0.2, 0.7)
    a, b = custom.to_ned(0.0, p, q), frames().to_ned(0.0, p, q)
    assert np.allclose(a.position, b.position, atol=1e-15) and np.allclose(a.q, b.q, atol=1e-15)


@pytest.mark.parametrize("kw", [{}, {"world_to_ned": "zup_xforward"}, {"world_to_ned": "quaternion",
                                 "world_quaternion": (0.9, 0.1, -0.3, math.sqrt(1 - 0.91))}])
def test_to_mocap_inverts_to_ned(kw):
    f = frames(**kw)
    pose = Pose(2.0, np.array([0.5, -1.0, -1.5]), euler_to_quat(0.2, 0.1, -2.0))
    p, q = f.to_mocap(pose)
    back = f.to_ned(2.0, p, q)
    assert np.allclose(back.position, pose.position, atol=1e-14) and np.allclose(back.q, pose.q, atol=1e-14)


def test_bad_frames_are_one_line(tmp_path):
    path = tmp_path / "mocap.toml"
    for body, fragment in (('[frames]\nworld_to_ned = "yup"\n', "frames.world_to_ned: must be one of"),
                           ("[frames]\nworld_quaternion = [1.0, 0.5, 0.0, 0.0]\n", "must be a unit quaternion"),
                           ("[frames]\nbody_quaternion = [1.0, 0.0]\n", "expected a list of 4 numbers"),
                           ("[tracking]\nlost_after_s = 0.0\n", "tracking.lost_after_s: must be in")):
        path.write_text(body)
        with pytest.raises(ConfigError) as err:
            load_mocap_config(path)
        assert fragment in str(err.value) and "\n" not in str(err.value), str(err.value)


# -- source URLs ----------------------------------------------------------------------------------
def test_source_urls():
    assert parse_source("udp:0.0.0.0:5005") == SourceSpec("udp-json", "0.0.0.0", 5005)
    assert parse_source("udp-json://127.0.0.1:5005") == SourceSpec("udp-json", "127.0.0.1", 5005)
    opti = parse_source("optitrack://10.0.0.5:1600?interface_ip=10.0.0.2")
    assert opti.connect_config() == {"hostname": "10.0.0.5", "port_command": "1600", "interface_ip": "10.0.0.2"}
    assert parse_source("optitrack://mocap").connect_config() == {"hostname": "mocap"}
    assert parse_source("vicon://vicon:801").connect_config() == {"hostname": "vicon:801"}
    assert parse_source("qualisys://qtm:22223").connect_config() == {"hostname": "qtm", "port": "22223"}
    assert parse_source("vrpn://tracker").kind == "vrpn"
    for bad in ("tcp:1.2.3.4:5", "udp-json://host", "optitrack://", "optitrack://h:99999", "natnet://h"):
        with pytest.raises(SourceError):
            parse_source(bad)


@pytest.mark.parametrize("argv, fragment", [
    (["--source", "udp:1.2.3.4"], "expected udp-json://HOST:PORT"),
    (["--source", "optitrack://127.0.0.1"], "needs --body NAME"),
])
def test_cli_source_errors_are_one_line(argv, fragment, capsys):
    from companion.mocap.cli import main
    try:
        code = main(["run", "--connect", "udpout:127.0.0.1:9", *argv])
    except SystemExit as done:
        code = done.code
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and err.count("\n") == 1, err


def test_cli_without_motioncapture_says_so_in_one_line(monkeypatch, capsys):
    from companion.mocap.cli import main
    monkeypatch.setitem(sys.modules, "motioncapture", None)         # import fails, as where no wheel exists
    code = main(["run", "--connect", "udpout:127.0.0.1:9", "--source", "vicon://127.0.0.1", "--body", "cf1"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "motioncapture" in err and "msmc-companion[mocap]" in err, err


# -- the lost-body report (a scripted library) ---------------------------------------------------
class ScriptedMocap:
    """motioncapture's MotionCapture as the source uses it: waitForNextFrame, then rigidBodies."""

    class Body:
        def __init__(self, p, q):
            self.position = np.array(p, dtype=np.float32)
            self.rotation = type("Q", (), dict(w=q[0], x=q[1], y=q[2], z=q[3]))()

    def __init__(self, clock, script):
        self.clock, self.script, self.i = clock, script, 0
        self.rigidBodies = {}

    def waitForNextFrame(self):
        if self.i >= len(self.script):
            time.sleep(3600)
        t, tracked = self.script[self.i]
        self.clock.t = t
        self.rigidBodies = {"cf": self.Body((0.1 * self.i, 0, 1), (1, 0, 0, 0))} if tracked else {"other": None}
        self.i += 1


def test_an_untracked_body_sends_nothing_is_reported_once_and_resumes():
    clock = type("Clock", (), {"t": 0.0, "__call__": lambda self: self.t})()
    script = [(0.01 * k, not 30 <= k < 60) for k in range(90)]         # untracked for 0.3 s from 0.3 s
    script[:0] = [(-0.3 + 0.01 * k, False) for k in range(25)]        # not yet tracked (reported: "not tracked yet")
    got, lines = [], []
    src = MotionCaptureSource(SourceSpec("optitrack", "h"), "cf", frames(), got.append, 0.2, clock)
    src.mocap = ScriptedMocap(clock, script)
    src.on_report = lines.append
    clock.t = -0.3
    src._last_tracked = -0.3                                           # connected then
    src.start()
    deadline = time.monotonic() + 5.0
    while src.frames_received < 115 and time.monotonic() < deadline:
        time.sleep(0.01)
    src.stop()
    assert len(got) == 60 and all(0.0 <= p.time < 0.295 or p.time > 0.595 for p in got)
    assert got[1].position - got[0].position == pytest.approx([0.0, 0.1, 0.0])   # mocap x is east
    assert got[0].position[2] == pytest.approx(-1.0)                              # and z up
    assert len(lines) == 4, "\n".join(lines)
    assert "not tracked yet" in lines[0] and "the stream has bodies: other" in lines[0]
    assert "tracked: forwarding" in lines[1]
    assert "not tracked for 0.2" in lines[2] and "the stream has bodies: cf, other" in lines[2]
    assert "tracked again after 0.31 s" in lines[3] and src.losses == 1 and not src.lost
    assert src.poll(0.9 + 0.25) is not None        # no frames at all: reported from the poll as well


# -- end to end: the NatNet server, libmotioncapture, mocap-bridge -------------------------------
class Autopilot:
    """A stand-in PX4 link: heartbeats to whoever talks to it, ODOMETRY recorded with receipt times."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, 1, 1)
        self.mav.robust_parsing = True
        self.odometry: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        peer, next_hb = None, 0.0
        hb = self.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0,
                                       mavlink2.MAV_STATE_STANDBY)
        while not self._stop.is_set():
            if peer is not None and time.monotonic() >= next_hb:
                self.sock.sendto(hb.pack(self.mav), peer)
                next_hb = time.monotonic() + 0.5
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            now = time.monotonic()
            for msg in self.mav.parse_buffer(data) or ():
                if msg.get_type() == "ODOMETRY":
                    self.odometry.append((now, msg))

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@pytest.fixture(scope="module")
def natnet_run(tmp_path_factory):
    """(trajectory, monotonic times just before and just after each frame's send, ODOMETRY received, the bridge's
    stdout lines with times, exit)."""
    if MISSING is not None:
        pytest.skip(MISSING)
    from tools.natnet_server import NatNetServer, circle_trajectory
    tmp = tmp_path_factory.mktemp("natnet")
    traj = circle_trajectory(PLAY_S, FRAME_HZ)
    traj.tracked[(traj.time >= UNTRACKED[0]) & (traj.time < UNTRACKED[1])] = False
    traj.save(tmp / "circle.csv")                     # the recorded trajectory, as the lab's server plays it
    cfg = tmp / "mocap.toml"
    cfg.write_text((REPO / "config" / "mocap.toml").read_text().replace(
        "rate_hz = 100.0", "rate_hz = 250.0").replace("position_noise_m = 0.005", "position_noise_m = 0.0").replace(
        "attitude_noise_deg = 0.5", "attitude_noise_deg = 0.0").replace("lost_after_s = 0.2", f"lost_after_s = "
                                                                        f"{LOST_AFTER_S}"))
    autopilot = Autopilot()
    sent: dict[int, tuple[float, float]] = {}
    lines: list[tuple[float, str]] = []
    with NatNetServer({"other": 7, "drone": 3}, command_port=0, data_port=0) as server:
        proc = subprocess.Popen([sys.executable, "-m", "companion.mocap.cli", "run", "--connect",
                                 f"udpout:127.0.0.1:{autopilot.port}", "--source",
                                 f"optitrack://127.0.0.1:{server.command_port}?interface_ip=127.0.0.1", "--body",
                                 "drone", "--config", str(cfg)], cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))

        def read():
            for line in proc.stdout:
                lines.append((time.monotonic(), line))

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            deadline = time.monotonic() + 60.0
            while not any("forwarding poses" in line for _, line in lines) and time.monotonic() < deadline:
                if proc.poll() is not None:
                    break
                time.sleep(0.02)
            from tools.natnet_server import Trajectory
            played = Trajectory.load(tmp / "circle.csv")
            server.play(played, "drone", on_frame=lambda i, *stamps: sent.setdefault(i, stamps)).join(PLAY_S + 30.0)
            time.sleep(0.3)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            reader.join(2.0)
            autopilot.close()
        stderr = proc.stderr.read()
    return played, sent, list(autopilot.odometry), lines, proc.returncode, stderr, server.requests


def expected_ned(traj, i):
    """The documented rotation (zup_yforward, flu) of played frame i, by the test's own oracle."""
    p = traj.position[i].astype(np.float32).astype(np.float64)      # NatNet carries float32
    q = traj.q[i]
    return ENU_TO_NED @ p, ENU_TO_NED @ Rotation.from_quat([*q[1:], q[0]]).as_matrix() @ FLU_TO_FRD.T


@needs_motioncapture
def test_every_odometry_is_a_played_frame_through_the_documented_rotation(natnet_run):
    traj, sent, odometry, lines, code, stderr, requests = natnet_run
    assert code == 0 and odometry, (code, stderr, [line for _, line in lines])
    assert requests.get(0) and requests.get(4), requests               # connect and model definition asked
    ned = np.array([ENU_TO_NED @ p for p in traj.position])
    matched = []
    for _, msg in odometry:
        pos = np.array([msg.x, msg.y, msg.z])
        i = int(np.argmin(np.linalg.norm(ned - pos, axis=1)))
        want_p, want_r = expected_ned(traj, i)
        # The position is a signed permutation of NatNet's float32 values: exact, and float32 again in ODOMETRY.
        assert np.array_equal(pos, want_p.astype(np.float32)), (i, pos, want_p)
        got_r = Rotation.from_quat([*msg.q[1:], msg.q[0]]).as_matrix()
        angle = Rotation.from_matrix(got_r @ want_r.T).magnitude()
        assert angle <= ATT_BOUND, (i, angle)
        assert msg.estimator_type == 2 and msg.frame_id == 1
        matched.append(i)
    assert traj.tracked[matched].all()
    assert all(b > a for a, b in zip(matched, matched[1:])), "a frame was sent twice or out of order"
    # The frame spacing on the circle (2 pi 1.5 m / 10 s / 120) is 7.9 mm, far above float32's 0.1 um: each
    # match is unambiguous. The bridge (rate 250 Hz) forwards each tracked frame it receives; libmotioncapture
    # keeps the newest of frames that queued together, so under load some are skipped, never repeated.
    tracked_sent = sum(1 for i in sent if traj.tracked[i])
    assert len(matched) >= 0.5 * tracked_sent, (len(matched), tracked_sent)


@needs_motioncapture
def test_an_untracked_body_stops_the_stream_is_reported_and_resumes(natnet_run):
    traj, sent, odometry, lines, code, _, _ = natnet_run
    first_untracked = int(np.argmax(~traj.tracked))
    first_back = first_untracked + int(np.argmax(traj.tracked[first_untracked:]))
    # A frame's send began at its first stamp and had returned by its second; a receipt lies after the first.
    t_lost, t_back = sent[first_untracked][1], sent[first_back]
    period = 1.0 / FRAME_HZ
    # While the body is untracked nothing new goes out: an ODOMETRY received in that time is a tracked frame, one
    # sent before (held up by the shared machine's scheduling) or the first one back, never an untracked pose,
    # repeated or made up.
    ned = np.array([ENU_TO_NED @ p for p in traj.position])
    during = [int(np.argmin(np.linalg.norm(ned - np.array([m.x, m.y, m.z]), axis=1)))
              for t, m in odometry if t_lost + SCHED_S < t < t_back[0]]
    assert all(i < first_untracked or i >= first_back for i in during), (
        "ODOMETRY went on while the body was untracked", during, (first_untracked, first_back))
    # The first tracked frame is reported ("tracked: forwarding"), and so is the end of the stream after the play.
    play = (sent[0][0], max(after for _, after in sent.values()))
    assert any("tracked: forwarding" in line for _, line in lines), [line for _, line in lines]
    lost = [t for t, line in lines if "not tracked for" in line and t < play[1]]
    back = [t for t, line in lines if "tracked again after" in line and t < play[1]]
    assert len(lost) == 1 and len(back) == 1, [(round(t - t_lost, 3), line[:60]) for t, line in lines]
    assert any("not tracked for" in line for t, line in lines if t > play[1]), "the end of the stream went unreported"
    # The gap since the last tracked frame's receipt reaches lost_after_s, and the bridge sees it at its next frame
    # or poll.
    assert sent[first_untracked - 1][0] + LOST_AFTER_S <= lost[0] <= t_lost + LOST_AFTER_S + period + POLL_S + SCHED_S
    assert t_back[0] <= back[0] <= t_back[1] + SCHED_S
    resumed = [t for t, _ in odometry if t >= t_back[0]]
    assert resumed and resumed[0] <= t_back[1] + SCHED_S
