"""`aifpong soak`: the slopes and the summary on made-up samples, its argument checks, and
one short real soak of the whole stack that must show no leak and no restart."""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import Children, free_port, small_vision_settings

from aifpong import soak
from aifpong.options import UsageError

# --- the pure part ---------------------------------------------------------------------------


def _samples(
    rss: dict[str, list[float]], interval_s: float = 60.0, hits_per_sample: int = 9
) -> list[dict]:
    """Samples every interval_s with the given RSS series, steady CPU and rates, and a
    match that returns 9 balls of 10."""
    n = len(next(iter(rss.values())))
    out = []
    for i in range(n):
        processes = {
            name: {
                "rss_mb": values[i],
                "rss_mb_peak": values[i] + 5.0,
                "cpu_cores": 0.25,
                "rate_hz": 99.0 if i else None,
                "rate_target_hz": 100.0,
                "drops_per_s": 3.0,
                "restarts": 0,
            }
            for name, values in rss.items()
        }
        out.append(
            {
                "t_s": i * interval_s,
                "processes": processes,
                "hits": i * hits_per_sample,
                "misses": i,
            }
        )
    return out


def test_the_slope_is_the_least_squares_one_per_hour() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 3600.0, 60.0)
    v = 100.0 + 0.01 * t + rng.normal(0, 0.5, t.size)  # 0.01 MB/s = 36 MB/h
    expected = np.polyfit(t, v, 1)[0] * 3600
    assert soak.slope_per_hour(list(t), list(v)) == pytest.approx(expected, rel=1e-9)
    assert soak.slope_per_hour([0.0, 60.0], [5.0, None]) is None  # one value: no slope
    assert soak.slope_per_hour([10.0, 10.0], [1.0, 2.0]) is None  # no spread in time
    assert soak.slope_per_hour([0.0, 1800.0, 3600.0], [1.0, None, 3.0]) == pytest.approx(2.0)


def test_the_median_slope_is_theil_sen_and_shrugs_off_a_lifted_sample() -> None:
    from scipy import stats

    rng = np.random.default_rng(2)
    t = np.arange(0.0, 600.0, 15.0)
    v = 165.0 + rng.normal(0, 0.2, t.size)
    v[[10, 11, 30]] += 15.0  # the allocator held 15 MB for a while, then gave it back
    expected = stats.theilslopes(v, t).slope * 3600
    assert soak.median_slope_per_hour(list(t), list(v)) == pytest.approx(expected, rel=1e-9)
    assert abs(soak.median_slope_per_hour(list(t), list(v))) < 5.0
    assert abs(soak.slope_per_hour(list(t), list(v))) > 5.0  # least squares follows them
    assert soak.median_slope_per_hour([0.0], [1.0]) is None


def test_a_steady_leak_is_found_and_a_flat_series_passes() -> None:
    """One process leaks 30 MB/h under noise, the other wanders around a level; the bound
    of 10 MB/h names the first alone. The warm-up's climb (a cache filling) is left out of
    the slopes."""
    rng = np.random.default_rng(1)
    minutes = np.arange(61)
    warming = np.minimum(minutes, 5) * 8.0  # 40 MB in the first five minutes, then flat
    leaky = 200.0 + warming + 0.5 * np.maximum(minutes - 5, 0) + rng.normal(0, 0.3, 61)
    flat = 150.0 + warming + rng.normal(0, 0.3, 61)
    samples = _samples({"leaky": list(leaky), "flat": list(flat)})

    summary = soak.summarise(samples, warmup_s=300.0, window_s=600.0, max_rss_slope=10.0)

    assert summary["leaks"] == ["leaky"]
    leak, steady = summary["processes"]["leaky"], summary["processes"]["flat"]
    assert leak["rss_slope_mb_per_h"] == pytest.approx(30.0, abs=1.0)
    assert leak["rss_median_slope_mb_per_h"] == pytest.approx(30.0, abs=1.0)
    assert abs(steady["rss_slope_mb_per_h"]) < 1.0
    assert abs(steady["rss_median_slope_mb_per_h"]) < 1.0
    assert steady["samples"] == 56  # minutes 5..60
    assert leak["rss_growth_mb"] == pytest.approx(leak["rss_mb_last"] - leak["rss_mb_first"])
    assert leak["rss_peak_mb"] == pytest.approx(max(leaky[5:]) + 5.0, abs=1e-3)
    assert steady["cpu_cores_mean"] == pytest.approx(0.25)
    assert steady["rate_fraction_min"] == pytest.approx(0.99)
    assert steady["drops_per_s_mean"] == pytest.approx(3.0)
    # Without the warm-up cut the flat series climbs: its first five minutes count.
    whole = soak.summarise(samples, warmup_s=0.0, window_s=600.0, max_rss_slope=10.0)
    assert whole["processes"]["flat"]["rss_slope_mb_per_h"] > 10.0


def test_the_hit_rate_is_given_per_window_from_the_running_counts() -> None:
    samples = _samples({"physics": [80.0] * 61})
    summary = soak.summarise(samples, warmup_s=300.0, window_s=600.0)
    windows = summary["hit_rate_windows"]
    assert [(w["from_s"], w["to_s"]) for w in windows] == [
        (600.0 * k, 600.0 * (k + 1)) for k in range(6)
    ]
    assert all(w["hits"] == 90 and w["misses"] == 10 for w in windows)
    assert all(w["hit_rate"] == pytest.approx(0.9) for w in windows)
    assert summary["hit_rate"] == pytest.approx(0.9)
    assert summary["hit_rate_slope_per_h"] == pytest.approx(0.0, abs=1e-9)
    assert summary["leaks"] == [] and summary["max_rss_slope_mb_per_h"] is None
    # A last window shorter than the others still counts.
    short = soak.hit_windows(samples[:16], 600.0)
    assert [(w["from_s"], w["to_s"]) for w in short] == [(0.0, 600.0), (600.0, 900.0)]


def test_restarts_count_over_the_whole_run() -> None:
    samples = _samples({"camera": [190.0] * 10})
    samples[1]["processes"]["camera"]["restarts"] = 1  # restarted during the warm-up
    for sample in samples[2:]:
        sample["processes"]["camera"]["restarts"] = 1
    summary = soak.summarise(samples, warmup_s=300.0, window_s=600.0)
    assert summary["processes"]["camera"]["restarts"] == 1


def _args(**given: float) -> argparse.Namespace:
    values = {"duration": 3600.0, "interval": 60.0, "warmup": 300.0, "window": 600.0}
    return argparse.Namespace(**{**values, **given})


def test_arguments_that_could_measure_nothing_are_refused() -> None:
    soak.check_arguments(_args())
    soak.check_arguments(_args(duration=150.0, interval=15.0, warmup=45.0, window=60.0))
    with pytest.raises(UsageError, match="--warmup 300 is not shorter than --duration 300"):
        soak.check_arguments(_args(duration=300.0))
    with pytest.raises(UsageError, match="fewer than two samples"):
        soak.check_arguments(_args(duration=400.0, interval=100.0, warmup=350.0))
    with pytest.raises(UsageError, match="--window 30 is shorter than --interval 60"):
        soak.check_arguments(_args(window=30.0))


def test_the_command_line_refuses_them_with_exit_2() -> None:
    from aifpong import cli

    assert cli.main(["soak", "--duration", "10", "--warmup", "20"]) == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["soak", "--warmup", "-5"])
    assert exc.value.code == 2


# --- a real soak -----------------------------------------------------------------------------

# The short soak: 150 s of the whole hierarchy, a sample every 15 s, the first 45 s left
# out, so the slopes rest on 8 samples over 105 s.
DURATION_S, INTERVAL_S, WARMUP_S = 150, 15, 45
# The bound on the median RSS slope (MB/h), from a 5-minute soak of the whole stack on a
# 2-core machine shared with other runs, its slopes over every 105 s span after 45 s:
# physics <= 0.3, proprio <= 6.5, the soak process (the router) <= 5.2, sensory <= 55 (its
# allocator holds 15 MB for tens of seconds at a time), camera up to 140 in its first two
# minutes (then flat, 3 MB above its start). 400 MB/h, near three times the highest, is a
# leak of 12 MB in the 105 s measured: level 4's ball-transition counts filling in (a step
# may add at most 1 / LEARN_CUTOFF entries; all n^2 of them are 50 MB) would show as one.
MAX_RSS_SLOPE_MB_PER_H = 400.0


@pytest.mark.e2e
def test_a_short_soak_samples_every_service_and_sees_no_leak(
    children: Children, small_vision_model, tmp_path: Path
) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    model_file = small_vision_model[0].save(tmp_path / "vision.npz")
    out = tmp_path / "soak.jsonl"
    proc = children.start(
        *small_vision_settings(model_file),
        "soak",
        "--duration", str(DURATION_S),
        "--interval", str(INTERVAL_S),
        "--warmup", str(WARMUP_S),
        "--window", "60",
        "--max-rss-slope", str(MAX_RSS_SLOPE_MB_PER_H),
        "--listen", endpoint,
        "--run-dir", str(tmp_path / "run"),
        "--log-dir", str(tmp_path / "logs"),
        "--out", str(out),
        "--json",
        stdout=subprocess.PIPE,
    )  # fmt: skip
    stdout, stderr = proc.communicate(timeout=DURATION_S + 120)
    err = stderr.decode(errors="replace")
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(stdout.decode().splitlines()[-1])

    services = ["physics", "camera", "sensory", "proprio", "intero"]
    assert list(summary["processes"]) == [*services, soak.SELF]
    assert summary["samples"] == DURATION_S // INTERVAL_S + 1
    for name in [*services, soak.SELF]:
        p = summary["processes"][name]
        assert p["samples"] == (DURATION_S - WARMUP_S) // INTERVAL_S + 1, name
        assert p["restarts"] == 0, (name, err[-2000:])
        assert p["rss_mb_first"] > 10.0, name
        assert p["cpu_cores_mean"] > 0.0, name
        assert p["rss_median_slope_mb_per_h"] < MAX_RSS_SLOPE_MB_PER_H, (name, p)
    for name in services:
        p = summary["processes"][name]
        assert p["rate_hz_mean"] > 0.0 and p["rate_fraction_min"] > 0.3, (name, p)
    assert summary["leaks"] == [] and summary["ok"] is True and summary["interrupted"] is False
    assert summary["hits"] + summary["misses"] >= 5
    assert summary["hit_rate_windows"]

    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["kind"] for line in lines] == [
        "start",
        *["sample"] * summary["samples"],
        "summary",
    ]
    rows = [line for line in lines if line["kind"] == "sample"]
    assert all(set(row["processes"]) == {*services, soak.SELF} for row in rows)
    assert all(row["processes"]["physics"]["out_hz"].get("physics/state") for row in rows[1:])
