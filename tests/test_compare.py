"""tools/compare.py: one row per case, identical results on 1 and 2 workers, the link model, dask."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
from companion.tools import compare  # noqa: E402

QUICK = ["--quick", "--missions", "paper_takeoff_hover_land,paper_stabilize", "--no-plots"]


def run_tool(out, *args):
    subprocess.run([sys.executable, str(ROOT / "tools" / "compare.py"), *QUICK, *args, "--out", str(out)],
                   check=True, capture_output=True, text=True, timeout=300)
    return json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


def test_quick_run_has_one_row_per_case_and_is_identical_on_one_and_two_workers(tmp_path):
    one, table = run_tool(tmp_path / "one", "--workers", "1")
    two, _ = run_tool(tmp_path / "two", "--workers", "2")
    assert one == two
    assert len(one) == 2 * 3
    assert {(r["mission"], r["controller"], r["path"]) for r in one} == {
        (m, c, "inprocess") for m in ("paper_takeoff_hover_land", "paper_stabilize")
        for c in ("msmc", "cascade", "geometric")}
    for r in one:
        assert {"settle_time_s", "rms_pos_err_m", "max_pos_err_m"} <= set(r)
    rows = [line for line in table.splitlines() if line.startswith("| paper_")]
    assert len(rows) == len(one)


def test_msmc_beats_the_baselines_with_the_model_error_on_the_takeoff_mission(tmp_path):
    rows = [compare.run_case(compare.Case("paper_takeoff_hover_land", c)) for c in ("msmc", "cascade", "geometric")]
    rms = {r["controller"]: r["rms_pos_err_m"] for r in rows}
    assert rms["msmc"] <= 0.5 * min(rms["cascade"], rms["geometric"])


def test_link_model_without_latency_or_loss_matches_the_in_process_cascade():
    direct = compare.run_case(compare.Case("paper_takeoff_hover_land", "cascade"))
    linked = compare.run_case(compare.Case("paper_takeoff_hover_land", "cascade", "link_model",
                                           link_rate_hz=250.0, latency_s=0.0))
    assert linked["rms_pos_err_m"] == pytest.approx(direct["rms_pos_err_m"], rel=0.1)


def test_link_model_delays_commands_by_two_latencies_and_drops_samples_deterministically():
    from companion.state import Reference, VehicleState
    from companion.msmc import ControlOutput

    class Echo:
        name = "echo"

        def reset(self):
            pass

        def step(self, t, state, ref, actuator_saturated=False):
            return ControlOutput(float(state.position[0]), np.zeros(3), np.zeros(3), {"m_hat": 1.0}, False)

    def thrusts(loss, seed):
        loop = compare.RateLoop(compare.CascadeConfig())
        link = compare.LinkModel(Echo(), loop, link_rate=100.0, latency=0.02, loss=loss, seed=seed)
        out = []
        for k in range(100):
            t = k * 0.002
            state = VehicleState(np.array([t, 0.0, 0.0]), np.zeros(3), np.zeros(3), np.zeros(3))
            out.append(link.step(t, state, Reference.hold([0.0, 0.0, 0.0])).thrust)
        return np.array(out)

    clean = thrusts(0.0, 0)
    assert np.all(clean[:20] == 0.0) and clean[20] == pytest.approx(0.0) and clean[25] == pytest.approx(0.01)
    assert np.array_equal(thrusts(0.3, 7), thrusts(0.3, 7))
    assert not np.array_equal(thrusts(0.3, 7), clean)


def test_breaking_point_reports_the_first_failure_on_each_side():
    rows = [dict(sweep_value=v, status="failed" if abs(v) >= 0.4 else "ok", failure="error > 0.5 m")
            for v in (-0.5, -0.4, -0.2, 0.0, 0.2, 0.4)]
    assert compare.breaking_point(rows) == "-0.4 (error > 0.5 m); +0.4 (error > 0.5 m)"
    rows = [dict(sweep_value=v, status="ok", failure="") for v in (0.0, 1.0, 2.0)]
    assert compare.breaking_point(rows) == "none to 2"


def test_dask_local_cluster_gives_the_same_rows():
    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed (extra 'dask')")
    cases = [compare.Case("paper_takeoff_hover_land", "geometric")]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        rows = compare.run_all(cases, workers=1, dask_address=cluster.scheduler_address)
    assert rows == [compare.run_case(cases[0])]
