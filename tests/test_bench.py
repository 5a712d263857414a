"""`aifpong bench --quick --json` runs end to end and reports every figure.

Only presence and sanity are asserted here; the speeds themselves are the benchmark's
output (README, closing notes), never thresholds in a test.
"""

from __future__ import annotations

import json
import subprocess
import sys

REQUIRED = {
    "physics_steps_per_s",
    "raw_mujoco_steps_per_s",
    "render_ms",
    "wavedec_ms",
    "fovea_sample_us",
    "bus_loop_latency_ms_p50",
    "bus_loop_latency_ms_p99",
    "recognition_us",
    "discrete_infer_us",
    "discrete_efe_us",
    "pymdp_infer_us",
    "pymdp_efe_us",
    "gf_step_us",
    "proprio_step_us",
    "proprio_filter_step_us",
    "sensory_step_ms",
    "sensory_step_opponent_ms",
    "intero_step_ms",
    "saccade_ms",
}


def test_bench_quick_json_reports_every_figure() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "aifpong.cli", "bench", "--quick", "--json"],
        capture_output=True,
        text=True,
        timeout=420,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(result) >= REQUIRED
    for key in REQUIRED:
        assert isinstance(result[key], float) and result[key] > 0, key
    assert result["bus_loop_latency_ms_p50"] <= result["bus_loop_latency_ms_p99"]
