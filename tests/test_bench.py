"""`aifpong bench --quick --json` runs end to end and reports every figure.

Only presence and sanity are asserted here; the speeds themselves are the benchmark's
output (README, closing notes), never thresholds in a test.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

REQUIRED = {
    "sim_realtime_factor",
    "sim_realtime_factor_oracle",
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
    "latency_sensorimotor_ms_p50",
    "latency_sensorimotor_ms_p99",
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
    # Levels 3+4 alone do a fraction of the whole hierarchy's work.
    assert result["sim_realtime_factor_oracle"] > result["sim_realtime_factor"]
    # Where the lockstep's CPU went: every core of each run, and the scheduler's rest.
    whole = {"physics", "camera", "sensory", "proprio", "intero", "lockstep"}
    assert set(result["sim_cpu_ms_per_sim_s"]) == whole
    assert set(result["sim_cpu_ms_per_sim_s_oracle"]) == whole - {"camera", "sensory"}
    for key in ("sim_cpu_ms_per_sim_s", "sim_cpu_ms_per_sim_s_oracle"):
        assert all(ms > 0 for ms in result[key].values()), result[key]
    # The camera renders (and so costs) in the vision run only, more than physics does.
    assert result["sim_cpu_ms_per_sim_s"]["camera"] > result["sim_cpu_ms_per_sim_s"]["physics"]


def test_the_hierarchy_latency_pairs_messages_by_their_stamps() -> None:
    """One sighting through the hierarchy, timed by publish wall times: the frame of the
    state at t0 = 0.05 is first sampled 7 ms after that state, its finding published 23 ms
    later, held by level 3's belief at t 0.09 (evidence age 0.04) 12 ms after that, whose
    command is first in force in the state at t 0.10, 16 ms later: 58 ms from world to
    world. Level 4's belief of level 3's t 0.09 comes 30 ms after it, the next level 3
    belief steering by it 4 ms later. A later level 3 belief holding the same sighting, a
    later sample of the same frame, are no new pairings; start-up messages are left out."""
    from types import SimpleNamespace as Msg

    from aifpong.bench.hierarchy import SETTLE_S, TOPICS, Timeline, hop_latencies, summarise

    base = 100.0
    states = [(base + 0.01 * k, Msg(t=0.01 * k, cmd_t=0.01 * (k - 1))) for k in range(15)]
    states[10] = (base + 0.108, Msg(t=0.10, cmd_t=0.09))
    by_topic = {
        "physics/state": states,
        "camera/fovea": [(base + 0.057, Msg(frame_t=0.05)), (base + 0.061, Msg(frame_t=0.05))],
        "sensory/belief": [(base + 0.080, Msg(sample_t=0.05))],
        "proprio/belief": [
            (base + 0.092, Msg(t=0.09, evidence_age_s=0.09 - 0.05, target_source="tracking")),
            (base + 0.102, Msg(t=0.10, evidence_age_s=0.10 - 0.05, target_source="tracking")),
            (base + 0.126, Msg(t=0.12, evidence_age_s=0.07, target_source="intero")),
        ],
        "intero/belief": [(base + 0.122, Msg(t=0.09))],
    }
    start_up = Msg(
        t=-1.0, cmd_t=-1.0, frame_t=-1.0, sample_t=-1.0, evidence_age_s=0.0, target_source=""
    )
    for topic in TOPICS:  # every topic spoke before base - SETTLE_S: the window is open
        by_topic[topic].insert(0, (base - SETTLE_S - 1.0, start_up))
    hops = hop_latencies(Timeline(by_topic))
    want = {
        "camera": 7.0,
        "sensory": 23.0,
        "proprio": 12.0,
        "motor": 16.0,
        "sensorimotor": 58.0,
        "intero": 30.0,
        "intero_to_proprio": 4.0,
    }
    assert {hop: len(values) for hop, values in hops.items()} == dict.fromkeys(want, 1)
    for hop, ms in want.items():
        assert hops[hop][0] == pytest.approx(ms, abs=1e-6), hop
    figures = summarise(hops)
    assert figures["latency_sensorimotor_ms_p99"] == pytest.approx(58.0)
    assert figures["latency_sightings"] == 1


def test_without_pymdp_the_discrete_bench_times_ours_and_says_what_to_install(
    monkeypatch,
) -> None:
    """A plain install lacks the peers extra (pymdp, JAX): the discrete section times our
    engine alone and names the extra instead of failing on the import."""
    import importlib.util

    from aifpong.bench import discrete as bench_discrete

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "pymdp" else real(name, *a)
    )
    out = bench_discrete.bench_discrete(quick=True)
    assert out["pymdp"] == bench_discrete.PEERS_MISSING and "[peers]" in out["pymdp"]
    assert out["discrete_infer_us"] > 0 and out["discrete_efe_us"] > 0
    assert not [key for key in out if key.startswith("pymdp_")]
