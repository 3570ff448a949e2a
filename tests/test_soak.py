"""The soak's short version (issue 10): 10 simulated minutes of chained paper missions in one
companion process against the mock in lockstep, at 50 Hz (the goals do not depend on the rate;
half the messages keep the suite short). The full run is ``tools/soak.py --hours 2``.

Bounds are the issue's goals: RSS flat within 5 MB after the first mission, the last mission's
tracking error within 10 % of the first's, m_hat's drift not growing (the last mission's final
m_hat within 1 % of the first's), and a log no bigger per control step than the companion's own
estimate when it checks the free space before arming. The latency's flatness is a wall-clock figure
and stays in the tool. In lockstep a wall-clock stale-telemetry limit measures the machine, not the
link: 2 s here, against scheduling hiccups of the shared machine over ten minutes.
"""

from __future__ import annotations

from pathlib import Path

from companion.app import LOG_BYTES_PER_STEP
from companion.tools.soak import MASS_DRIFT, RSS_FLAT_MB, TRACKING_SAME, soak


def test_ten_simulated_minutes_of_missions_in_one_process(tmp_path, companion_toml):
    config = companion_toml(replace=(("stale_timeout = 0.3", "stale_timeout = 2.0"),))
    r = soak(600.0, rate=50.0, log_dir=tmp_path / "logs", companion_args=("--config", str(config)))
    assert r.returncode == 0, r.tail
    assert len(r.rms_m) == r.missions >= 20 and r.simulated_s >= 590.0
    assert len(r.rss_mb) == r.missions
    assert max(r.rss_mb[1:]) - r.rss_mb[0] <= RSS_FLAT_MB, r.rss_mb
    assert abs(r.rms_m[-1] / r.rms_m[0] - 1.0) <= TRACKING_SAME, r.rms_m
    assert abs(r.m_hat_kg[-1] / r.m_hat_kg[0] - 1.0) <= MASS_DRIFT, r.m_hat_kg
    assert r.log_bytes <= LOG_BYTES_PER_STEP * r.control_steps
