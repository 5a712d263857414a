"""aifpong sweep: the grid's syntax and its errors, the rows and the intervals over seeds
(the pure core, no Ray); then real sweeps on real Ray processes: a local Ray of 2 workers
and a head started apart by `ray start`, each giving the rows simulate() gives here; a
worker killed mid-sweep, its run retried by Ray; and, without Ray, how to get it.

Every Ray process the tests start lives in a session of its own (start_new_session), and
its files under a short temporary RAY_TMPDIR: teardown ends what is left of those sessions
by pid and checks that no process is left that names the temporary folder.
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port  # tests/ is on sys.path (rootdir conftest)

from aifpong import cli, sweep
from aifpong.match import simulate
from shared.config import load_config

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAVE_RAY, reason="Ray is not installed: pip install -e '.[sweep]'"
)
RAY = Path(sys.executable).parent / "ray"
PACES, SERVE_MAXES, SEEDS = (0.6, 0.9), (2.0, 2.8), (0, 1, 2, 3)
GRID = [
    "--grid",
    "physics.paddle_speed=" + ",".join(map(str, PACES)),
    "--grid",
    "physics.serve_speed_max=" + ",".join(map(str, SERVE_MAXES)),
]
# 2 keys x 2 values x 4 seeds, one serve of the tracker each: cheap, but real runs.
SWEEP = [*GRID, "--agents", "tracker", "--seeds", "0-3", "--serves", "1"]
RAY_MEMORY_MB = 100
VOLATILE = {"wall_seconds"}
IDENTITY = {"run", "variant", "physics.paddle_speed", "physics.serve_speed_max"}


# --- the grid's syntax and its errors (no Ray) ------------------------------------------------


def test_values_split_at_top_level_commas_only() -> None:
    assert sweep.split_values("0.6, 0.9") == ["0.6", "0.9"]
    assert sweep.split_values('[1, 2],[3],"a,b",x') == ["[1, 2]", "[3]", '"a,b"', "x"]
    assert sweep.split_values(r'"a\",b",c') == [r'"a\",b"', "c"]
    with pytest.raises(sweep.GridError, match="unbalanced"):
        sweep.split_values("[1, 2")


def test_an_axis_parses_its_values_as_set_does() -> None:
    axis = sweep.parse_axis("physics.serve_toward=player,random")
    assert axis.key == "physics.serve_toward"
    assert [s.value for s in axis.settings] == ["player", "random"]
    axis = sweep.parse_axis("proprio.prediction_horizons_s=[0.1, 0.2],[0.3]")
    assert [s.value for s in axis.settings] == [[0.1, 0.2], [0.3]]
    (checked,) = sweep.parse_axes(["physics.paddle_speed=1,0.5"], None, [])
    assert [s.value for s in checked.settings] == [1.0, 0.5]  # as the config holds them
    assert [s.override for s in checked.settings] == [
        "physics.paddle_speed=1",
        "physics.paddle_speed=0.5",
    ]


@pytest.mark.parametrize(
    ("grid", "words"),
    [
        (["physics.paddle_speed"], "must look like section.key=value1"),
        (["paddle_speed=1,2"], "the key must be section.key"),
        (["physics.paddle_speed="], "names no values"),
        (["physics.paddle_speed=1,,2"], "an empty value"),
        (["physics.paddle_speed=1,1.0"], "given twice"),
        (["physics.no_such_key=1,2"], "'physics.no_such_key' is unknown"),
        (["nosection.key=1"], "section 'nosection' is unknown"),
        (["physics.paddle_speed=fast"], "physics.paddle_speed=fast: config key"),
        (["physics.paddle_speed=0.5,99"], "physics.paddle_speed=99: .* above its maximum"),
        (["physics.seed=1,2"], "--seeds"),
        (["physics.paddle_speed=1", "physics.paddle_speed=2"], "given twice"),
        (["physics.serve_speed_min=0.5,3"], "serve_speed_min=3: .*exceeds"),
    ],
)
def test_bad_grids_are_refused_naming_what_is_wrong(grid: list[str], words: str) -> None:
    with pytest.raises(sweep.GridError, match=words):
        sweep.plan_sweep(grid, "tracker", "0", 1)


def test_a_point_whose_values_clash_is_refused_naming_the_point() -> None:
    # Each value is fine alone (serve_speed_min defaults below 1.5); together they clash.
    grid = ["physics.serve_speed_min=1.0,1.9", "physics.serve_speed_max=1.5,2.0"]
    with pytest.raises(sweep.GridError, match=re.escape("grid point physics.serve_speed_min=1.9 ")):
        sweep.plan_sweep(grid, "tracker", "0", 1)


def test_a_key_both_set_and_swept_is_refused() -> None:
    with pytest.raises(sweep.GridError, match="both --set and --grid"):
        sweep.plan_sweep(
            ["physics.paddle_speed=1,2"], "tracker", "0", 1, None, ["physics.paddle_speed=3"]
        )


@pytest.mark.parametrize(
    ("text", "seeds"), [("0", (0,)), ("0-3", (0, 1, 2, 3)), ("5,1-2", (5, 1, 2))]
)
def test_seeds_are_lists_and_ranges(text: str, seeds: tuple[int, ...]) -> None:
    assert sweep.parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "a", "3-1", "-1", "0-2,2", "1-x", f"{2**31}"])
def test_bad_seeds_are_refused(text: str) -> None:
    with pytest.raises(sweep.GridError, match="--seeds"):
        sweep.parse_seeds(text)


def test_agents_are_the_compare_variants_and_the_plain_agents() -> None:
    known = sweep.known_agents()
    assert {"random", "tracker", "intercept", "aif", "aif-oracle", "aif-fovea-naive"} <= set(known)
    assert sweep.parse_agents("aif-oracle,tracker", known) == ("aif-oracle", "tracker")
    for text, words in [("nobody", "unknown nobody"), ("tracker,", "empty"), ("aif,aif", "twice")]:
        with pytest.raises(sweep.GridError, match=words):
            sweep.parse_agents(text, known)


def test_the_grid_expands_points_x_agents_x_seeds_in_order() -> None:
    plan = sweep.plan_sweep(GRID[1::2], "tracker,intercept", "0-3", 2)
    assert len(plan.runs) == 2 * 2 * 2 * 4 and plan.keys == (
        "physics.paddle_speed",
        "physics.serve_speed_max",
    )
    assert [r.index for r in plan.runs] == list(range(32))
    first, last = plan.runs[0], plan.runs[-1]
    assert [s.value for s in first.point] == [0.6, 2.0] and first.agent == "tracker"
    assert [s.value for s in last.point] == [0.9, 2.8] and last.agent == "intercept"
    assert [r.seed for r in plan.runs[:5]] == [0, 1, 2, 3, 0]  # seeds vary fastest
    cfg = plan.configs[last.point]
    assert (cfg.physics.paddle_speed, cfg.physics.serve_speed_max) == (0.9, 2.8)
    # No --grid: one point, the base config.
    assert len(sweep.plan_sweep([], "tracker", "0-1", 1).runs) == 2


def test_a_sweep_of_aif_refuses_a_shared_counts_file() -> None:
    with pytest.raises(sweep.GridError, match="save_counts"):
        sweep.plan_sweep([], "aif", "0", 1, None, ['intero.save_counts="x.npz"'])


def test_the_command_line_refuses_bad_input_with_status_2(capsys: pytest.CaptureFixture) -> None:
    """Through the real parser, before anything runs (--dry-run needs no Ray either)."""
    for argv, words in [
        (["sweep", "--grid", "physics.nope=1", "--dry-run"], "physics.nope"),
        (["sweep", "--grid", "physics.paddle_speed=", "--dry-run"], "names no values"),
        (["sweep", "--agents", "x", "--dry-run"], "unknown x"),
        (["sweep", "--out", "runs.txt", "--dry-run"], ".jsonl or .csv"),
        (["sweep", "--figures", "figs", "--dry-run"], "at least one --grid"),
    ]:
        assert cli.main(argv) == 2, argv
        assert words in capsys.readouterr().err
    assert cli.main(["sweep", *SWEEP, "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 16 and out[0] == (
        "#0 tracker seed 0 physics.paddle_speed=0.6 physics.serve_speed_max=2.0"
    )


# --- rows, intervals, outputs (no Ray) --------------------------------------------------------


def test_the_t_interval_is_mean_plus_minus_t_s_over_root_n() -> None:
    interval = sweep.t_interval([0.8, 0.9, 1.0, 0.7])
    s = (0.05 / 3) ** 0.5  # squares about the mean 0.85: 0.0025 + 0.0025 + 0.0225 + 0.0225
    assert interval.n == 4 and interval.mean == pytest.approx(0.85)
    assert interval.sd == pytest.approx(s)
    assert interval.half == pytest.approx(3.182446305 * s / 2)  # t(0.975, 3 dof)
    assert sweep.t_interval([0.5, 0.5]).half == 0.0
    one = sweep.t_interval([0.5])
    assert (one.sd, one.half) == (None, None)
    d = interval.as_dict()
    assert d["low"] == pytest.approx(0.85 - interval.half) and d["high"] > d["mean"]


def _row(run: int, pace: float, variant: str, rate: float | None, rmse: float | None = None):
    return {
        "run": run,
        "physics.paddle_speed": pace,
        "variant": variant,
        "hit_rate": rate,
        "mean_hits_per_rally": 1.0,
        "ball_rmse_m": rmse,
    }


def test_the_summary_has_a_cell_per_point_and_agent_over_its_seeds() -> None:
    rows = [
        _row(0, 0.6, "tracker", 1.0),
        _row(1, 0.6, "tracker", 0.5),
        _row(2, 0.6, "aif-oracle", 0.9, 0.02),
        _row(3, 0.6, "aif-oracle", 0.7, 0.04),
        _row(4, 0.9, "tracker", None),  # no hit and no miss: no rate
    ]
    cells = sweep.summarize(rows, ["physics.paddle_speed"])
    assert [(c.point, c.variant, c.runs) for c in cells] == [
        ((("physics.paddle_speed", 0.6),), "tracker", 2),
        ((("physics.paddle_speed", 0.6),), "aif-oracle", 2),
        ((("physics.paddle_speed", 0.9),), "tracker", 1),
    ]
    assert cells[0].stats["hit_rate"].mean == 0.75 and "ball_rmse_m" not in cells[0].stats
    assert cells[1].stats["ball_rmse_m"].mean == pytest.approx(0.03)
    assert "hit_rate" not in cells[2].stats
    series = sweep.figure_series(cells, "physics.paddle_speed")
    assert list(series) == ["tracker", "aif-oracle"]
    assert [x for x, _ in series["tracker"]] == [0.6]


def test_a_row_is_the_run_then_the_result_flattened() -> None:
    plan = sweep.plan_sweep(["physics.paddle_speed=0.6"], "aif-oracle", "3", 1)
    result = {"agent": "aif", "seed": 3, "hit_rate": 0.5, "score": {"player": 1, "opponent": 2}}
    row = sweep.row_of(plan.runs[0], result)
    assert row == {
        "run": 0,
        "physics.paddle_speed": 0.6,
        "variant": "aif-oracle",
        "agent": "aif",
        "seed": 3,
        "hit_rate": 0.5,
        "score.player": 1,
        "score.opponent": 2,
    }


def test_rows_are_written_as_json_lines_or_csv(tmp_path: Path) -> None:
    rows = [{"run": 0, "a": 1.5, "list": [1, 2], "none": None}, {"run": 1, "b": "x"}]
    sweep.write_rows(tmp_path / "r.jsonl", rows)
    lines = (tmp_path / "r.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == rows
    sweep.write_rows(tmp_path / "r.csv", rows)
    with open(tmp_path / "r.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert table == [
        {"run": "0", "a": "1.5", "list": "[1, 2]", "none": "", "b": ""},
        {"run": "1", "a": "", "list": "", "none": "", "b": "x"},
    ]


def test_an_address_where_nothing_listens_is_refused_at_once() -> None:
    with pytest.raises(ConnectionError, match="no Ray head answers"):
        sweep.check_reachable(f"127.0.0.1:{free_port()}", timeout=2)
    with socket.create_server(("127.0.0.1", 0)) as server:
        sweep.check_reachable(f"127.0.0.1:{server.getsockname()[1]}")
    sweep.check_reachable("auto")  # Ray's to resolve


# --- without Ray ------------------------------------------------------------------------------


def test_without_ray_the_sweep_says_how_to_install_it() -> None:
    """`import ray` made to fail as it does when the package is missing (None in
    sys.modules makes the import raise ImportError), then the real command line."""
    code = (
        "import sys; sys.modules['ray'] = None; from aifpong import cli; "
        f"sys.exit(cli.main(['sweep', *{SWEEP!r}]))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2, result.stderr
    assert "pip install -e '.[sweep]'" in result.stderr
    assert "Traceback" not in result.stderr


# --- real Ray processes -----------------------------------------------------------------------


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (zombies aside)."""
    out = subprocess.run(
        ["ps", "-e", "-o", "pid=,sid=,stat="], capture_output=True, text=True, check=True
    ).stdout
    rows = [line.split() for line in out.splitlines()]
    return [int(p) for p, s, stat in rows if int(s) == sid and not stat.startswith("Z")]


def _end_session(sid: int, grace: float = 10.0) -> list[int]:
    """SIGTERM, then SIGKILL, every process left in session ``sid`` (ours: the session was
    made for a process this test started); the pids that were still there."""
    left = _session_pids(sid)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in _session_pids(sid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + grace
        while _session_pids(sid) and time.monotonic() < deadline:
            time.sleep(0.2)
    return left


def _naming(text: str) -> list[str]:
    """Command lines of live processes that contain ``text``."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError):
            words = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if text in words:
                found.append(f"{cmdline.parent.name}: {words[:200]}")
    return found


@pytest.fixture(scope="module")
def ray_env() -> Iterator[dict[str, str]]:
    """The environment of the tests' Ray processes: a short temporary RAY_TMPDIR (Ray's
    socket paths must stay short), no usage reports, no RAY_ADDRESS of the caller's. At
    teardown no process may still name the folder."""
    folder = tempfile.mkdtemp(prefix="aifray-", dir="/tmp")
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", sweep.DIE_ONCE_ENV)}
    env.update(RAY_TMPDIR=folder, RAY_USAGE_STATS_ENABLED="0", MUJOCO_GL="egl")
    try:
        yield env
    finally:
        left = _naming(folder)
        shutil.rmtree(folder, ignore_errors=True)
        assert not left, f"Ray processes left behind: {left}"


def _run_in_session(
    args: list[str], env: dict[str, str], timeout: float = 240
) -> subprocess.CompletedProcess:
    """`aifpong ARGS` in a session of its own; afterwards nothing of the session may be
    left (what is left is ended, and the test fails)."""
    cmd = [sys.executable, "-m", "aifpong.cli", *args]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            out, err = proc.communicate()
        deadline = time.monotonic() + 15
        while _session_pids(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)  # ray.shutdown's processes finishing
        left = _end_session(proc.pid)
    assert not left, f"processes of the sweep left behind: {left}\n{err}"
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.fixture(scope="module")
def ray_head(ray_env: dict[str, str]) -> Iterator[str]:
    """A Ray head started apart (`ray start --head --block`, 2 CPUs, a small object store,
    every port free-chosen); its address. Teardown stops it by its pid and ends what is
    left of its session."""
    port = free_port()
    log = Path(ray_env["RAY_TMPDIR"]) / "head.log"
    cmd = [
        str(RAY),
        "start",
        "--head",
        "--block",
        f"--port={port}",
        "--node-ip-address=127.0.0.1",
        "--num-cpus=2",
        f"--object-store-memory={RAY_MEMORY_MB * 2**20}",
        "--include-dashboard=false",
        f"--dashboard-port={free_port()}",
        f"--dashboard-agent-listen-port={free_port()}",
        f"--ray-client-server-port={free_port()}",
        "--disable-usage-stats",
        f"--temp-dir={ray_env['RAY_TMPDIR']}",
    ]
    with open(log, "w") as fh:
        head = subprocess.Popen(
            cmd, env=ray_env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 90
        while "Ray runtime started" not in log.read_text():
            assert head.poll() is None, f"ray start exited {head.returncode}:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"no Ray head within 90 s:\n{log.read_text()}"
            time.sleep(0.3)
        yield f"127.0.0.1:{port}"
    finally:
        head.terminate()  # --block: the head's processes are stopped, then it exits
        try:
            head.wait(timeout=40)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()
        left = _end_session(head.pid)
        assert not left, f"processes of the Ray head left behind: {left}"


@pytest.fixture(scope="module")
def expected() -> dict[tuple[float, float, int], dict[str, Any]]:
    """What simulate() returns here, in this process, for every run of the grid (without
    wall_seconds), by (paddle speed, top serve speed, seed)."""
    out = {}
    for pace in PACES:
        for top in SERVE_MAXES:
            cfg = load_config(
                None, [f"physics.paddle_speed={pace}", f"physics.serve_speed_max={top}"]
            )
            for seed in SEEDS:
                result = sweep.flatten(simulate(cfg, "tracker", 1, seed))
                out[pace, top, seed] = {k: v for k, v in result.items() if k not in VOLATILE}
    return out


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _assert_rows_are_simulates(rows: list[dict[str, Any]], expected: dict) -> None:
    """The 16 runs in order, each row the run's identity and simulate()'s very result."""
    assert [r["run"] for r in rows] == list(range(16))
    for row in rows:
        key = (row["physics.paddle_speed"], row["physics.serve_speed_max"], row["seed"])
        assert row["variant"] == "tracker"
        result = {k: v for k, v in row.items() if k not in IDENTITY | VOLATILE}
        assert result == expected[key], key


def _sweep(env: dict[str, str], out: Path, *extra: str) -> subprocess.CompletedProcess:
    """The grid's sweep, its rows to ``out``, its summary as JSON on stdout."""
    return _run_in_session(["sweep", *SWEEP, "--out", str(out), "--json", *extra], env)


@needs_ray
def test_a_local_ray_of_two_workers_gives_simulates_results(
    ray_env: dict[str, str], expected: dict, tmp_path: Path
) -> None:
    out, figures = tmp_path / "local.jsonl", tmp_path / "figures"
    start = time.perf_counter()
    result = _sweep(
        ray_env,
        out,
        "--workers=2",
        f"--object-store-mb={RAY_MEMORY_MB}",
        f"--figures={figures}",
        "--progress",
    )
    wall = time.perf_counter() - start
    assert result.returncode == 0, result.stderr
    assert "16 runs on a local Ray of 2 CPUs" in result.stderr
    assert "aifpong sweep: 16/16 #" in result.stderr  # a plain line per finished run
    _assert_rows_are_simulates(_rows(out), expected)
    summary = json.loads(result.stdout)
    assert summary["runs"] == summary["done"] == 16
    cells = summary["cells"]
    assert [c["runs"] for c in cells] == [4] * 4
    assert all(c["hit_rate"]["n"] == 4 for c in cells)
    assert sorted(p.name for p in figures.iterdir()) == [
        "physics.paddle_speed.png",
        "physics.serve_speed_max.png",
    ]
    print(f"local sweep of 16 runs: {wall:.1f} s")


@needs_ray
def test_a_head_started_apart_gives_the_same_results(
    ray_head: str, ray_env: dict[str, str], expected: dict, tmp_path: Path
) -> None:
    out = tmp_path / "head.jsonl"
    start = time.perf_counter()
    result = _sweep(ray_env, out, f"--address={ray_head}", "--no-progress")
    wall = time.perf_counter() - start
    assert result.returncode == 0, result.stderr
    assert f"16 runs on the Ray cluster at {ray_head} (2 CPUs in all)" in result.stderr
    _assert_rows_are_simulates(_rows(out), expected)
    print(f"sweep of 16 runs on the separate head: {wall:.1f} s")


@needs_ray
def test_a_killed_worker_is_retried_and_the_sweep_completes(
    ray_head: str, ray_env: dict[str, str], expected: dict, tmp_path: Path
) -> None:
    marker, out = tmp_path / "died", tmp_path / "retried.jsonl"
    env = {**ray_env, sweep.DIE_ONCE_ENV: str(marker)}
    result = _sweep(env, out, f"--address={ray_head}", "--no-progress", "--retries=2")
    assert result.returncode == 0, result.stderr
    dead = int(marker.read_text())  # a worker did die: the pid it wrote before it went
    assert not Path(f"/proc/{dead}").exists()
    _assert_rows_are_simulates(_rows(out), expected)


@needs_ray
def test_without_retries_the_killed_run_is_reported_missing(
    ray_head: str, ray_env: dict[str, str], tmp_path: Path
) -> None:
    """The control, on two runs: it is Ray's retry that saved the run above."""
    marker, out = tmp_path / "died", tmp_path / "no-retry.jsonl"
    env = {**ray_env, sweep.DIE_ONCE_ENV: str(marker)}
    args = ["sweep", "--agents=tracker", "--seeds=0-1", "--serves=1", f"--out={out}", "--json"]
    result = _run_in_session([*args, f"--address={ray_head}", "--no-progress", "--retries=0"], env)
    assert result.returncode == 1, result.stderr
    assert marker.exists()
    (missing,) = {0, 1} - {r["run"] for r in _rows(out)}
    assert f"run #{missing} tracker seed {missing} failed" in result.stderr
    assert json.loads(result.stdout)["done"] == 1


def test_sim_plays_a_sweep_run_the_same(expected: dict) -> None:
    """One run of the grid under `aifpong sim`, its --set as the grid point's."""
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "aifpong.cli",
            "--set",
            "physics.paddle_speed=0.9",
            "sim",
            "--agent",
            "tracker",
            "--set",
            "physics.serve_speed_max=2.8",
            "--serves",
            "1",
            "--seed",
            "2",
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    played = sweep.flatten(json.loads(result.stdout))
    assert {k: v for k, v in played.items() if k not in VOLATILE} == expected[0.9, 2.8, 2]
