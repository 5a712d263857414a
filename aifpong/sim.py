"""`aifpong sim`: play an agent against the world in lockstep and report the match.

``aifpong sim`` plays an agent against the world for a number of serves
(:func:`aifpong.match.simulate`) and reports hits, misses and the score; the same seed
gives the same result. The agent is a baseline (random, tracker, intercept) or ``aif``: the
active inference levels named by ``--levels`` (sensory, proprio, intero; by default the
whole hierarchy from vision), which also reports ``ball_rmse_m`` (level 3's believed ball
position against the truth) and, with the sensory level, ``gaze_on_ball_rate``. Every run
reports the player's hits per rally (a learning curve: ``--plot-learning``); ``--compare``
plays every variant on the same serves, as a sweep of one grid point
(:mod:`aifpong.sweep`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from aifpong.match import (
    AIF_AGENT,
    LEARNING_WINDOW,
    LEVELS,
    VARIANTS,
    VISIONS,
    naive_agent,
    parse_levels,
    simulate,
    with_seed,
)
from aifpong.options import positive_integer, progress_option
from shared.config import Config, ConfigError, load_config

# camera/frame's rate in a run recorded with --record (unless the user set one): enough
# frames for a video of the match.
RECORD_FRAME_RATE_HZ = 25.0
COMPARE = "aifpong sim --compare"  # how --compare's lines on stderr begin


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `aifpong sim` (--config/--set only if the caller has not added its own)."""
    from services.baseline.core import AGENTS

    parser.add_argument(
        "--agent",
        choices=(*AGENTS, AIF_AGENT),
        default=None,
        help="a baseline player, or aif: the active inference levels (default: baseline.agent)",
    )
    parser.add_argument(
        "--levels",
        default=None,
        metavar="LIST",
        help="comma-separated levels for --agent aif, of "
        f"{','.join(LEVELS)} (default: the whole hierarchy; with --vision oracle, proprio,intero)",
    )
    parser.add_argument(
        "--vision",
        choices=VISIONS,
        default=None,
        help="level 3's ball evidence (default: proprio.evidence); oracle = the true position, "
        "degraded by proprio.oracle_noise_m / oracle_rate_hz / oracle_dropout; fovea = level "
        "2's belief (runs the camera and the sensory level)",
    )
    parser.add_argument(
        "--naive",
        action="store_true",
        help="learn the game from scratch: level 4 starts from flat Dirichlet counts "
        "(intero.naive) and steers level 3 alone (proprio.fuse_prediction=false)",
    )
    parser.add_argument(
        "--load-counts",
        metavar="FILE.npz",
        default=None,
        help="level 4 starts from these learned counts (intero.load_counts)",
    )
    parser.add_argument(
        "--save-counts",
        metavar="FILE.npz",
        default=None,
        help="write level 4's learned counts here at the end (intero.save_counts)",
    )
    parser.add_argument(
        "--plot-learning",
        metavar="FILE.png",
        default=None,
        help="write the learning curve (player hits per rally over the rallies) to FILE.png",
    )
    parser.add_argument(
        "--record",
        metavar="OUT.mcap",
        default=None,
        help="write every message every core publishes to OUT.mcap (log time = sim time; "
        "read it with aifpong info / replay); camera/frame then runs at "
        f"{RECORD_FRAME_RATE_HZ:g} Hz, for a video, unless camera.frame_rate_hz is set. Only "
        "--vision fovea runs the camera: other runs record no frames",
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="play every variant on the same serves (baselines, level 3 with and without "
        "level 4, oracle and fovea, naive) and print one table (or JSON keyed by variant)",
    )
    parser.add_argument(
        "--jobs",
        type=positive_integer,
        default=os.cpu_count() or 1,
        help="--compare: variants played at once, on a local Ray of N CPUs (in local worker "
        "processes without Ray; default: the cores)",
    )
    parser.add_argument("--serves", type=positive_integer, default=200, help="rallies to play")
    parser.add_argument("--seed", type=int, default=0, help="physics seed (baseline: seed + 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    present = parser._option_string_actions  # argparse has no public "has option" query
    if "--config" not in present:
        parser.add_argument("--config", metavar="FILE", help="TOML laid over the defaults")
    if "--set" not in present:
        parser.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override one config key, e.g. physics.paddle_speed=1.2; repeatable",
        )
    progress_option(parser)


def compare(
    cfg: Config, serves: int, seed: int, jobs: int, progress: bool
) -> tuple[dict[str, Any], dict[str, str]]:
    """Every variant on the same serves, as the sweep of one grid point (the variants x
    [seed], :func:`aifpong.sweep.point_plan`): on a new local Ray of ``jobs`` CPUs, with
    the sweep's progress and retries, when Ray is installed; else in ``jobs`` local worker
    processes, said once on stderr. Each run is deterministic, so where and in which order
    they run changes nothing. ({name: result} in VARIANTS order, {name: why it failed})."""
    from aifpong import sweep

    plan = sweep.point_plan(cfg, tuple(VARIANTS), (seed,), serves)
    mode = sweep.progress_mode(progress, sys.stderr.isatty())
    try:
        ray = sweep.import_ray()
    except ImportError:
        print(
            f"{COMPARE}: Ray is not installed, so the variants run in {jobs} local worker "
            f"processes; {sweep.INSTALL_HINT} runs them on Ray",
            file=sys.stderr,
        )
        results, failures = sweep.run_plan_locally(plan, jobs, mode, COMPARE)
    else:
        where = sweep.Where(workers=jobs)
        results, failures = sweep.run_plan_on_ray(ray, plan, where, mode, COMPARE)
    return _by_variant(plan.runs, results), _by_variant(plan.runs, failures)


def _by_variant(runs: Sequence[Any], found: dict[int, Any]) -> dict[str, Any]:
    """{run index: x} -> {variant: x}, in the runs' order, for the runs found."""
    return {run.agent: found[run.index] for run in runs if run.index in found}


def _print_comparison(results: dict[str, Any], serves: int, seed: int) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{COMPARE}: {serves} serves, seed {seed}")
    for column in ("variant", "hit rate", "hits", "misses", "hits/rally", "ball RMSE", "gaze"):
        table.add_column(column, justify="left" if column == "variant" else "right")
    for name, r in results.items():
        rate, rmse, gaze = r["hit_rate"], r.get("ball_rmse_m"), r.get("gaze_on_ball_rate")
        table.add_row(
            name,
            "-" if rate is None else f"{rate:.1%}",
            str(r["hits"]),
            str(r["misses"]),
            f"{r['mean_hits_per_rally'] or 0.0:.2f}",
            "-" if rmse is None else f"{rmse * 100:.1f} cm",
            "-" if gaze is None else f"{gaze:.1%}",
        )
    Console().print(table)


def run(args: argparse.Namespace) -> int:
    """`aifpong sim`: play, then print the summary (JSON or a table); 2 on config errors."""
    if getattr(args, "compare", False):
        return _run_compare(args)
    try:
        cfg = _config_of(args)
        seed = args.seed
        with_seed(cfg, seed)  # refuse a bad seed before anything runs
        if args.vision is not None:
            cfg = dataclasses.replace(
                cfg, proprio=dataclasses.replace(cfg.proprio, evidence=args.vision)
            )
        levels = parse_levels(args.levels, cfg.proprio.evidence)
        cfg = _with_counts_files(cfg, args, levels)
        if args.naive:
            if "intero" not in levels:
                raise ConfigError("--naive is level 4's: add intero to --levels")
            if cfg.intero.load_counts:
                raise ConfigError("--naive starts from flat counts: drop --load-counts")
            cfg = naive_agent(cfg)
        plot = _plot_path(args.plot_learning)
        record = _record_path(getattr(args, "record", None))
    except ConfigError as exc:
        print(f"aifpong sim: {exc}", file=sys.stderr)
        return 2
    agent = args.agent or cfg.baseline.agent
    if record is not None:
        cfg = _for_recording(cfg, args, agent, levels)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    result = simulate(
        cfg, agent, args.serves, seed, progress=progress, levels=levels, record=record
    )
    if plot is not None:
        plot_learning(result, plot)
    if args.json:
        print(json.dumps(result))
    else:
        _print_table(result)
    return 0


def _with_counts_files(cfg: Config, args: argparse.Namespace, levels: Sequence[str]) -> Config:
    """cfg with --load-counts / --save-counts as intero.load_counts / save_counts; a file
    to load is checked now (ConfigError naming it: missing, unreadable, another grid)."""
    changes = {
        key: value
        for key, value in (("load_counts", args.load_counts), ("save_counts", args.save_counts))
        if value is not None
    }
    if changes and "intero" not in levels:
        raise ConfigError("--load-counts and --save-counts are level 4's: add intero to --levels")
    cfg = dataclasses.replace(cfg, intero=dataclasses.replace(cfg.intero, **changes))
    if cfg.intero.load_counts and "intero" in levels:
        from services.intero.core import initial_counts
        from services.intero.model import Bins

        try:
            initial_counts(cfg, Bins.of(cfg.physics, cfg.intero))
        except ValueError as exc:
            raise ConfigError(f"intero.load_counts: {exc}") from None
    return cfg


def _run_compare(args: argparse.Namespace) -> int:
    """`aifpong sim --compare`: every variant on the same serves; one table or JSON; 2 on
    config errors, 1 when a variant failed (the others are shown)."""
    try:
        cfg = _config_of(args)
        with_seed(cfg, args.seed)
        chosen = [
            flag
            for flag, value in (
                ("--agent", args.agent),
                ("--levels", args.levels),
                ("--vision", args.vision),
                ("--naive", args.naive or None),
                ("--plot-learning", args.plot_learning),
                ("--load-counts", args.load_counts),
                ("--save-counts", args.save_counts),
                ("--record", getattr(args, "record", None)),
            )
            if value is not None
        ]
        if chosen:
            raise ConfigError(f"--compare runs its own variants: drop {', '.join(chosen)}")
    except ConfigError as exc:
        print(f"aifpong sim: {exc}", file=sys.stderr)
        return 2
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    results, failures = compare(cfg, args.serves, args.seed, args.jobs, progress)
    if args.json:
        print(json.dumps(results))
    else:
        _print_comparison(results, args.serves, args.seed)
    for name, why in failures.items():
        print(f"{COMPARE}: variant {name} failed: {why}", file=sys.stderr)
    return 1 if failures else 0


def _record_path(text: str | None) -> Any:
    """The recording's path, refused before the run when it cannot be written."""
    if text is None:
        return None
    from aifpong.recording.files import RecordingError, check_output

    try:
        return check_output(text)
    except RecordingError as exc:
        raise ConfigError(f"--record: {exc}") from None


def _frame_rate_set(args: argparse.Namespace) -> bool:
    """Whether the user chose camera.frame_rate_hz (in --set or the --config file)."""
    import tomllib

    from shared.config import parse_override

    for text in getattr(args, "overrides", None) or []:
        keys, _ = parse_override(text)
        if [k.strip() for k in keys] == ["camera", "frame_rate_hz"]:
            return True
    path = getattr(args, "config", None)
    if not path:
        return False
    with open(path, "rb") as fh:  # load_config has read and validated it already
        return "frame_rate_hz" in tomllib.load(fh).get("camera", {})


def _for_recording(
    cfg: Config, args: argparse.Namespace, agent: str, levels: Sequence[str]
) -> Config:
    """cfg for a recorded run: camera/frame at RECORD_FRAME_RATE_HZ unless the user set
    its rate (a video needs more than the monitor's few frames a second)."""
    if agent != AIF_AGENT or "sensory" not in levels:
        print(
            "aifpong sim: no camera in this run (--vision fovea has one): the recording "
            "holds no camera/frame",
            file=sys.stderr,
        )
        return cfg
    if _frame_rate_set(args):
        return cfg
    camera = dataclasses.replace(cfg.camera, frame_rate_hz=RECORD_FRAME_RATE_HZ)
    return dataclasses.replace(cfg, camera=camera)


def _plot_path(text: str | None):
    """The figure's path, refused before the run when it cannot be written."""
    from pathlib import Path

    if text is None:
        return None
    path = Path(text)
    if path.suffix.lower() != ".png":
        raise ConfigError(f"--plot-learning {text!r}: the figure is a .png file")
    if not path.parent.exists():
        raise ConfigError(f"--plot-learning {text!r}: folder {path.parent} does not exist")
    return path


def plot_learning(result: dict[str, Any], path: Any) -> None:
    """The learning curve: the player's hits in each rally, their moving mean over
    LEARNING_WINDOW rallies, and the first and last windows' means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hits = np.asarray(result["hits_per_rally"], dtype=float)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    rally = np.arange(1, len(hits) + 1)
    ax.plot(rally, hits, ".", color="0.6", markersize=4, label="hits in the rally")
    k = min(LEARNING_WINDOW, len(hits))
    if k:
        mean = np.convolve(hits, np.ones(k) / k, mode="valid")
        ax.plot(rally[k - 1 :], mean, color="C0", lw=2, label=f"mean of the last {k} rallies")
    first, last = result["hits_per_rally_first50"], result["hits_per_rally_last50"]
    if first is not None:
        ax.axhline(first, color="C3", ls="--", lw=1, label=f"first {k}: {first:.2f}")
        ax.axhline(last, color="C2", ls="--", lw=1, label=f"last {k}: {last:.2f}")
    what = [",".join(result.get("levels", [])) or result["agent"]]
    what += [result["evidence"]] if result.get("evidence") else []
    what += ["naive"] if result.get("naive") else []
    ax.set(
        xlabel="rally",
        ylabel="player hits per rally",
        title=f"learning curve: {result['agent']} ({', '.join(what)}), seed {result['seed']}",
    )
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _config_of(args: argparse.Namespace) -> Config:
    """The CLI's validated config when it made one, else from --config/--set."""
    cfg = getattr(args, "cfg", None)
    if isinstance(cfg, Config):
        return cfg
    return load_config(getattr(args, "config", None), getattr(args, "overrides", None) or [])


def _print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"aifpong sim: {result['agent']}, seed {result['seed']}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    rate = result["hit_rate"]
    rows = [
        ("serves", str(result["serves"])),
        ("hits", str(result["hits"])),
        ("misses", str(result["misses"])),
        ("hit rate", "-" if rate is None else f"{rate:.1%}"),
        (
            "score (player : opponent)",
            f"{result['score']['player']} : {result['score']['opponent']}",
        ),
        ("mean hits per rally", f"{result['mean_hits_per_rally'] or 0.0:.2f}"),
        (
            f"hits per rally, first / last {LEARNING_WINDOW}",
            f"{result['hits_per_rally_first50'] or 0.0:.2f} / "
            f"{result['hits_per_rally_last50'] or 0.0:.2f}",
        ),
        ("timeouts", str(result["timeouts"])),
        ("sim seconds", f"{result['sim_seconds']:.1f}"),
        *_aif_rows(result),
        ("wall seconds", f"{result['wall_seconds']:.2f}"),
    ]
    for name, value in rows:
        table.add_row(name, value)
    Console().print(table)


def _aif_rows(result: dict[str, Any]) -> list[tuple[str, str]]:
    if result["agent"] != AIF_AGENT:
        return []
    rmse, gaze = result["ball_rmse_m"], result["gaze_on_ball_rate"]
    return [
        ("levels", ",".join(result["levels"])),
        ("evidence", result["evidence"]),
        ("ball RMSE (level 3)", "-" if rmse is None else f"{rmse * 100:.2f} cm"),
        ("gaze on ball", "-" if gaze is None else f"{gaze:.1%}"),
    ]


def main(argv: list[str] | None = None) -> int:
    """`python -m aifpong.sim ...`: the same as `aifpong sim ...`."""
    parser = argparse.ArgumentParser(prog="aifpong sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
