"""`aifpong vision`: train and test the weak generative models, draw their figures.

The composition root of vision (DESIGN.md section 5): it gathers training frames from the
real pipeline (the physics core playing a baseline under the lockstep scheduler, with
random serves, the three baseline agents in turn, and a fraction of frames re-posed at
random so every cell sees every class it can) -> FrameRenderer (grey + segmentation) ->
wavelets.pyramid, and hands triplets and cell labels to shared.vision.model.

Subcommands (progress on stderr, ``--json`` for one JSON object on stdout):

- ``train [--frames N] [--seed S] [--out FILE]``: fit, then measure the confusion matrices
  on held-out frames (vision.test_frames, vision.test_seed) and save them in the file;
- ``test-gaussians``: held-out log likelihood per level and the Mahalanobis calibration;
- ``test-models``: accuracy, confusion per level and per acuity, ball vs not-ball balanced
  accuracy (also saved into the model file unless ``--no-save``);
- ``figures --out DIR``: the seed's Figures 1 and 2 and the learned presence maps.

``ensure_default_model(cfg)`` trains and caches the default model when its file is missing
or was trained under another configuration (config hash).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from aifpong.options import positive_integer, progress_option
from shared.config import Config, repo_path
from shared.vision import labels as lab
from shared.vision import model as vm
from shared.vision.model import config_hash

AGENT_CYCLE = ("random", "tracker", "intercept")
BATCH_FRAMES = 32  # frames per statistics update (bincount over a batch at once)
CHI2_LEVELS = (0.5, 0.9, 0.99)
SEED_MAX = 2**31 - 1
CONFUSION_DOC = (
    "counts on held-out frames, every cell and fovea position; confusion_level[k-1, t, p]: "
    "level-k weak model alone (one triplet, prior p(z|u_k)), true class t, argmax p; "
    "confusion_acuity[h-1, j-1, t, p]: sample at acuity h (levels h..5, prior p(z|u_h)) "
    "against the label t of its level-j cell, j >= h (zero for j < h); row-normalise for "
    "p(predicted | true)"
)


# --- configuration ------------------------------------------------------------------------


def model_path(cfg: Config) -> Path:
    """vision.model_path, relative paths taken from the repository root."""
    return repo_path(cfg.vision.model_path)


def shrinkage(cfg: Config) -> vm.Shrinkage:
    v = cfg.vision
    return vm.Shrinkage(
        v.null_strength, v.mean_strength, v.cov_strength, v.class_floor, v.class_smoothing
    )


# --- frames from the real pipeline ----------------------------------------------------------


@dataclasses.dataclass
class Frame:
    """One rendered frame: grey image, pyramid, flat triplets (10912, 3), labels (10912,)."""

    grey: np.ndarray
    pyramid: Any
    triplets: np.ndarray
    labels: np.ndarray


class FrameSource:
    """Renders poses the way the camera does and turns them into triplets and labels."""

    def __init__(self, cfg: Config) -> None:
        import mujoco

        from shared import world
        from shared.vision.render import FrameRenderer

        self.cfg = cfg
        self.model = world.build_model(cfg.physics, cfg.opponent)
        self.data = mujoco.MjData(self.model)
        self.layout = world.Layout.of(self.model)
        self.renderer = FrameRenderer(self.model)

    def frame(self, ball: np.ndarray, player: np.ndarray, opponent: np.ndarray) -> Frame:
        from shared import world
        from shared.vision import wavelets

        world.set_pose(
            self.model, self.data, self.layout, self.cfg.physics.player_x, ball, player, opponent
        )
        grey = self.renderer.grey(self.data)
        pyr = wavelets.pyramid(grey)
        triplets = np.concatenate([np.moveaxis(d, 0, -1).reshape(-1, 3) for d in pyr.details])
        per_level = lab.cell_labels(
            self.renderer.labels(self.data), self.cfg.vision.label_min_fraction
        )
        labels = np.concatenate([z.ravel() for z in per_level])
        return Frame(grey, pyr, triplets, labels)

    def close(self) -> None:
        self.renderer.close()


def random_pose(cfg: Config, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Ball uniform over the field inside the goal lines, paddles uniform over their travel."""
    from shared.world import BALL_HALF_Y, PADDLE_HALF_Y

    p = cfg.physics
    ball = np.array([rng.uniform(-p.goal_x, p.goal_x), rng.uniform(-BALL_HALF_Y, BALL_HALF_Y)])
    px = p.player_x + rng.uniform(-0.5, 0.5) * p.player_x_range
    player = np.array([px, rng.uniform(-PADDLE_HALF_Y, PADDLE_HALF_Y)])
    opponent = np.array([p.opponent_x, rng.uniform(-PADDLE_HALF_Y, PADDLE_HALF_Y)])
    return ball, player, opponent


def _segment_seed(seed: int, segment: int) -> int:
    return int(np.random.SeedSequence([seed, segment]).generate_state(1)[0]) % SEED_MAX


def _collector(into: list, topic: str) -> Callable[[str, Any], None]:
    """A Lockstep tap that appends every message published on ``topic`` to ``into``."""

    def tap(published: str, msg: Any) -> None:
        if published == topic:
            into.append(msg)

    return tap


def poses(cfg: Config, seed: int) -> Iterator[tuple[np.ndarray, ...]]:
    """Endless (ball, player, opponent) poses: every Nth state of lockstep play, segments of
    vision.segment_frames cycling the agents, random serves; a fraction re-posed at random."""
    from aifpong.lockstep import Lockstep
    from aifpong.match import with_seed
    from services.baseline.core import BaselineCore
    from services.physics.core import STATE_TOPIC, PhysicsCore

    v = cfg.vision
    segment = 0
    while True:
        s = _segment_seed(seed, segment)
        seg_cfg = with_seed(cfg, s)
        seg_cfg = dataclasses.replace(
            seg_cfg, physics=dataclasses.replace(seg_cfg.physics, serve_toward="random")
        )
        rng = np.random.default_rng([seed, segment, 1])
        agent = AGENT_CYCLE[segment % len(AGENT_CYCLE)]
        states: list = []
        sched = Lockstep(
            [PhysicsCore(seg_cfg), BaselineCore(seg_cfg, agent)],
            taps=[_collector(states, STATE_TOPIC)],
        )
        seen = made = 0
        while made < v.segment_frames:
            sched.step()
            for st in states:
                seen += 1
                if seen % v.render_every or made >= v.segment_frames:
                    continue
                made += 1
                if rng.random() < v.random_pose_fraction:
                    yield random_pose(cfg, rng)
                else:
                    yield np.asarray(st.ball), np.asarray(st.player), np.asarray(st.opponent)
            states.clear()
        segment += 1


def frames(cfg: Config, n: int, seed: int, source: FrameSource | None = None) -> Iterator[Frame]:
    """n frames of the pipeline for a seed (the same seed gives the same frames)."""
    own = source is None
    source = source or FrameSource(cfg)
    try:
        for i, pose in enumerate(poses(cfg, seed)):
            if i >= n:
                break
            yield source.frame(*pose)
    finally:
        if own:
            source.close()


# --- progress -------------------------------------------------------------------------------


@contextlib.contextmanager
def progress_bar(enabled: bool, description: str, total: int) -> Iterator[Callable[[int], None]]:
    """advance(n) on a rich progress bar on stderr (a no-op when disabled)."""
    if not enabled:
        yield lambda n: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    with bar:
        task = bar.add_task(description, total=total)
        yield lambda n: bar.update(task, advance=n)


# --- training -------------------------------------------------------------------------------


def train(
    cfg: Config, n_frames: int | None = None, seed: int | None = None, progress: bool = False
) -> vm.WeakModels:
    """Gather n_frames from play seeded ``seed``, accumulate the statistics, fit."""
    n_frames = cfg.vision.train_frames if n_frames is None else n_frames
    seed = cfg.vision.train_seed if seed is None else seed
    stats = vm.Stats(eps=cfg.vision.null_eps)
    start = time.perf_counter()
    batch_v: list[np.ndarray] = []
    batch_z: list[np.ndarray] = []

    def flush() -> None:
        if batch_v:
            index = np.tile(np.arange(vm.N_CELLS), len(batch_v))
            stats.add(index, np.concatenate(batch_z), np.concatenate(batch_v))
            stats.frames += len(batch_v)
            batch_v.clear()
            batch_z.clear()

    with progress_bar(progress, "vision: training frames", n_frames) as advance:
        for frame in frames(cfg, n_frames, seed):
            batch_v.append(frame.triplets)
            batch_z.append(frame.labels)
            if len(batch_v) == BATCH_FRAMES:
                flush()
            advance(1)
        flush()
    meta = {
        "config_hash": config_hash(cfg, n_frames, seed),
        "train_seed": seed,
        "train_seconds": time.perf_counter() - start,
        "label_min_fraction": cfg.vision.label_min_fraction,
    }
    return vm.fit(stats, shrinkage(cfg), meta)


# --- evaluation -----------------------------------------------------------------------------


def _upsample(grid: np.ndarray, factor: int) -> np.ndarray:
    """A coarse grid's values on a grid finer by ``factor`` along both axes."""
    return np.repeat(np.repeat(grid, factor, axis=0), factor, axis=1)


def _levels(flat: np.ndarray) -> list[np.ndarray]:
    """Flat per-cell values (10912, ...) as per-level grids (rows_k, cols_k, ...)."""
    from shared import geometry as geo

    return [
        flat[vm.level_slice(k)].reshape(*geo.level_shape(k), *flat.shape[1:])
        for k in range(1, geo.N_LEVELS + 1)
    ]


def frame_confusions(model: vm.WeakModels, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Confusion counts of one frame, every cell and every fovea position evaluated.

    level[k-1, t, p]: the level-k weak model alone, q(z | v_k, u_k) with prior p(z | u_k),
    against the cell's label. acuity[h-1, j-1, t, p]: a sample at acuity h (levels h..5
    under a fovea in each level-h cell), q from the sum of its levels' log likelihoods and
    p(z | u_h), against the label of the sample's level-j cell, j >= h.
    """
    n = vm.N_CLASSES
    ll = model.loglik_cells(np.arange(vm.N_CELLS), frame.triplets)
    ll_grid = _levels(ll)
    prior_grid = _levels(model.log_prior)
    label_grid = _levels(frame.labels.astype(np.int64))
    levels = len(ll_grid)
    level = np.zeros((levels, n, n), dtype=np.int64)
    acuity = np.zeros((levels, levels, n, n), dtype=np.int64)
    for k in range(levels):
        pred = np.argmax(prior_grid[k] + ll_grid[k], axis=-1)
        level[k] = np.bincount((label_grid[k] * n + pred).ravel(), minlength=n * n).reshape(n, n)
    for h in range(levels):
        total = prior_grid[h].copy()
        for k in range(h, levels):
            total += _upsample(ll_grid[k], 1 << (k - h))
        pred = np.argmax(total, axis=-1)
        for j in range(h, levels):
            truth = _upsample(label_grid[j], 1 << (j - h))
            counts = np.bincount((truth * n + pred).ravel(), minlength=n * n)
            acuity[h, j] = counts.reshape(n, n)
    return level, acuity


def balanced_ball(conf: np.ndarray) -> float | None:
    """Balanced accuracy of ball vs not-ball, (TPR + TNR) / 2, from a 4 x 4 count matrix."""
    b = lab.BALL
    pos, neg = conf[b].sum(), conf.sum() - conf[b].sum()
    if pos == 0 or neg == 0:
        return None
    tpr = conf[b, b] / pos
    tnr = (neg - (conf[:, b].sum() - conf[b, b])) / neg
    return float(0.5 * (tpr + tnr))


def _accuracy(conf: np.ndarray) -> float:
    return float(np.trace(conf) / max(conf.sum(), 1))


def _per_class_recall(conf: np.ndarray) -> dict[str, float | None]:
    from shared.world import CLASSES

    rows = conf.sum(axis=1)
    return {c: (float(conf[i, i] / rows[i]) if rows[i] else None) for i, c in enumerate(CLASSES)}


def evaluate_models(
    model: vm.WeakModels, cfg: Config, n_frames: int, seed: int, progress: bool = False
) -> dict[str, Any]:
    """Confusions over held-out frames; stores them in ``model.confusion`` (counts)."""
    levels = 5
    level = np.zeros((levels, 4, 4), dtype=np.int64)
    acuity = np.zeros((levels, levels, 4, 4), dtype=np.int64)
    with progress_bar(progress, "vision: test-models frames", n_frames) as advance:
        for frame in frames(cfg, n_frames, seed):
            lv, ac = frame_confusions(model, frame)
            level += lv
            acuity += ac
            advance(1)
    model.confusion = {"level": level, "acuity": acuity}
    model.meta["confusion_frames"] = n_frames
    model.meta["confusion_seed"] = seed
    model.meta["confusion_doc"] = CONFUSION_DOC
    return models_summary(level, acuity, n_frames, seed)


def models_summary(
    level: np.ndarray, acuity: np.ndarray, n_frames: int, seed: int
) -> dict[str, Any]:
    """The JSON summary of test-models (held-out frames, every cell / fovea position).

    - ``levels[k]``: the level-k weak model alone, one triplet, against the cell's label;
    - ``acuity[h]``: a sample at acuity h (the triplets of levels h..5 under the fovea)
      against the label of its level-h cell, with its balanced accuracy also against the
      labels of the coarser cells it lies in (``ball_balanced_accuracy_vs_level``);
    - ``full_acuity_ball_balanced_accuracy_by_level[k]``: what a full-acuity sample says
      about its level-k cell, using the triplets about blocks that contain that cell
      (levels k..5; the finer ones describe sub-blocks): the acuity-k figure above.
    """
    out: dict[str, Any] = {"frames": n_frames, "seed": seed, "levels": {}, "acuity": {}}
    for k in range(level.shape[0]):
        c = level[k]
        out["levels"][str(k + 1)] = {
            "accuracy": _accuracy(c),
            "recall": _per_class_recall(c),
            "ball_balanced_accuracy": balanced_ball(c),
            "confusion": c.tolist(),
        }
    for h in range(acuity.shape[0]):
        c = acuity[h, h]
        out["acuity"][str(h + 1)] = {
            "accuracy": _accuracy(c),
            "recall": _per_class_recall(c),
            "ball_balanced_accuracy": balanced_ball(c),
            "ball_balanced_accuracy_vs_level": {
                str(j + 1): balanced_ball(acuity[h, j]) for j in range(h, acuity.shape[1])
            },
            "confusion": c.tolist(),
        }
    out["full_acuity_ball_balanced_accuracy_by_level"] = {
        h: row["ball_balanced_accuracy"] for h, row in out["acuity"].items()
    }
    return out


def evaluate_gaussians(
    model: vm.WeakModels, cfg: Config, n_frames: int, seed: int, progress: bool = False
) -> dict[str, Any]:
    """Held-out log likelihood per level and Mahalanobis calibration against chi2(3)."""
    from scipy.stats import chi2

    from shared import geometry as geo

    levels = geo.N_LEVELS
    thresholds = np.array([chi2.ppf(q, vm.DIM) for q in CHI2_LEVELS])
    ll_sum = np.zeros(levels)
    gauss_sum = np.zeros(levels)
    n_all = np.zeros(levels, dtype=np.int64)
    n_live = np.zeros(levels, dtype=np.int64)
    inside = np.zeros((levels, len(CHI2_LEVELS)), dtype=np.int64)
    level_of = np.repeat(np.arange(levels), [geo.n_cells(k) for k in range(1, levels + 1)])
    cells = np.arange(vm.N_CELLS)
    with progress_bar(progress, "vision: test-gaussians frames", n_frames) as advance:
        for frame in frames(cfg, n_frames, seed):
            z = frame.labels.astype(np.int64)
            ll = model.loglik_cells(cells, frame.triplets)[cells, z]
            ll_sum += np.bincount(level_of, ll, minlength=levels)
            n_all += np.bincount(level_of, minlength=levels)
            live = ~vm.is_null(frame.triplets, model.eps)
            idx, zl = cells[live], z[live]
            d2 = model.mahalanobis2(idx, frame.triplets[live])[np.arange(idx.size), zl]
            gauss = model.log_norm[idx, zl] - 0.5 * d2
            lv = level_of[live]
            gauss_sum += np.bincount(lv, gauss, minlength=levels)
            n_live += np.bincount(lv, minlength=levels)
            for i, t in enumerate(thresholds):
                inside[:, i] += np.bincount(lv[d2 <= t], minlength=levels)
            advance(1)
    return gaussians_summary(ll_sum, gauss_sum, n_all, n_live, inside, thresholds, n_frames, seed)


def gaussians_summary(ll_sum, gauss_sum, n_all, n_live, inside, thresholds, n_frames, seed):
    """The JSON summary of test-gaussians (means per level, calibration table)."""
    per_level = {}
    for k in range(len(n_all)):
        live = int(n_live[k])
        per_level[str(k + 1)] = {
            "triplets": int(n_all[k]),
            "non_null": live,
            "mean_loglik": float(ll_sum[k] / max(n_all[k], 1)),
            "mean_gaussian_loglik_non_null": float(gauss_sum[k] / live) if live else None,
            "inside": {
                str(q): (float(inside[k, i] / live) if live else None)
                for i, q in enumerate(CHI2_LEVELS)
            },
        }
    total = int(n_live.sum())
    return {
        "frames": n_frames,
        "seed": seed,
        "chi2_3": {str(q): float(t) for q, t in zip(CHI2_LEVELS, thresholds, strict=True)},
        "levels": per_level,
        "inside_all_levels": {
            str(q): float(inside[:, i].sum() / max(total, 1)) for i, q in enumerate(CHI2_LEVELS)
        },
    }


# --- the default model ---------------------------------------------------------------------


def train_and_measure(
    cfg: Config,
    n_frames: int | None = None,
    seed: int | None = None,
    test_frames: int | None = None,
    progress: bool = False,
) -> tuple[vm.WeakModels, dict[str, Any] | None]:
    """Train, then measure the confusions on held-out frames (kept in the model)."""
    model = train(cfg, n_frames, seed, progress)
    n_test = cfg.vision.test_frames if test_frames is None else test_frames
    summary = None
    if n_test > 0:
        summary = evaluate_models(model, cfg, n_test, cfg.vision.test_seed, progress)
    return model, summary


def ensure_default_model(cfg: Config, progress: bool | None = None) -> vm.WeakModels:
    """The model at vision.model_path, trained and cached first when the file is missing or
    its config hash is not this configuration's (progress on stderr while training)."""
    path = model_path(cfg)
    cached = _cached(path, config_hash(cfg))
    if cached is not None:
        return cached
    path.parent.mkdir(parents=True, exist_ok=True)
    # Several services may start at once: one trains, the others wait on the lock and
    # then find the fresh file.
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cached = _cached(path, config_hash(cfg))
        if cached is not None:
            return cached
        show = sys.stderr.isatty() if progress is None else progress
        why = "missing" if not path.exists() else "trained under another configuration"
        print(f"aifpong vision: model {path} {why}; training it", file=sys.stderr)
        model, _ = train_and_measure(cfg, progress=show)
        model.save(path)
        return model


def _cached(path: Path, wanted_hash: str) -> vm.WeakModels | None:
    """The model at path if it exists, reads, and was trained under ``wanted_hash``."""
    meta = vm.read_meta(path) if path.exists() else None
    if meta is None or meta.get("config_hash") != wanted_hash:
        return None
    try:
        return vm.WeakModels.load(path)
    except (ValueError, KeyError, OSError):
        return None


# --- command line ---------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    progress_option(p)


def _tested(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", metavar="FILE", help="model file (default: vision.model_path)")
    p.add_argument("--frames", type=positive_integer, help="held-out frames (vision.test_frames)")
    p.add_argument("--seed", type=int, help="held-out seed (vision.test_seed)")
    _common(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`aifpong vision {train, test-gaussians, test-models, figures}`."""
    sub = parser.add_subparsers(dest="vision_command", metavar="ACTION", required=True)
    p = sub.add_parser("train", help="gather frames, fit the weak models, save them")
    p.add_argument("--frames", type=positive_integer, help="training frames (vision.train_frames)")
    p.add_argument("--seed", type=int, help="training seed (vision.train_seed)")
    p.add_argument("--out", metavar="FILE", help="model file (default: vision.model_path)")
    p.add_argument(
        "--test-frames",
        type=int,
        help="held-out frames for the saved confusions (vision.test_frames; 0: none)",
    )
    _common(p)
    _tested(sub.add_parser("test-gaussians", help="held-out likelihood and calibration"))
    p = sub.add_parser("test-models", help="held-out accuracy and confusion matrices")
    _tested(p)
    p.add_argument("--no-save", action="store_true", help="do not store the confusions")
    p = sub.add_parser("figures", help="the seed's Figures 1 and 2 and presence maps (PNG)")
    p.add_argument("--out", metavar="DIR", default="out/vision", help="output folder")
    p.add_argument("--model", metavar="FILE", help="model file (default: vision.model_path)")
    p.add_argument("--seed", type=int, default=7, help="seed of the frame drawn")
    _common(p)


def run(args: argparse.Namespace) -> int:
    """Dispatch `aifpong vision ACTION` (args.cfg validated by the CLI)."""
    cfg: Config = args.cfg
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    action = {
        "train": _cmd_train,
        "test-gaussians": _cmd_test_gaussians,
        "test-models": _cmd_test_models,
        "figures": _cmd_figures,
    }[args.vision_command]
    result = action(cfg, args, progress)
    if args.json:
        print(json.dumps(result))
    else:
        _print_summary(args.vision_command, result)
    return 0


def _load(cfg: Config, path: str | None, progress: bool) -> tuple[vm.WeakModels, Path]:
    if path is None:
        return ensure_default_model(cfg, progress), model_path(cfg)
    return vm.WeakModels.load(path), Path(path)


def _cmd_train(cfg: Config, args: argparse.Namespace, progress: bool) -> dict[str, Any]:
    out = Path(args.out) if args.out else model_path(cfg)
    start = time.perf_counter()
    model, summary = train_and_measure(cfg, args.frames, args.seed, args.test_frames, progress)
    model.save(out)
    result = {
        "model": str(out),
        "frames": model.meta["frames"],
        "seed": model.meta["train_seed"],
        "config_hash": model.meta["config_hash"],
        "train_seconds": model.meta["train_seconds"],
        "total_seconds": time.perf_counter() - start,
    }
    if summary is not None:
        result["ball_balanced_accuracy"] = {
            k: v["ball_balanced_accuracy"] for k, v in summary["levels"].items()
        }
    return result


def _held_out(cfg: Config, args: argparse.Namespace) -> tuple[int, int]:
    n = args.frames or cfg.vision.test_frames
    return n, cfg.vision.test_seed if args.seed is None else args.seed


def _cmd_test_gaussians(cfg: Config, args: argparse.Namespace, progress: bool) -> dict:
    model, path = _load(cfg, args.model, progress)
    n, seed = _held_out(cfg, args)
    return {"model": str(path), **evaluate_gaussians(model, cfg, n, seed, progress)}


def _cmd_test_models(cfg: Config, args: argparse.Namespace, progress: bool) -> dict:
    model, path = _load(cfg, args.model, progress)
    n, seed = _held_out(cfg, args)
    summary = evaluate_models(model, cfg, n, seed, progress)
    if not args.no_save:
        model.save(path)
    return {"model": str(path), **summary}


def _cmd_figures(cfg: Config, args: argparse.Namespace, progress: bool) -> dict:
    from shared.vision import figures

    model, path = _load(cfg, args.model, progress)
    rng = np.random.default_rng(args.seed)
    source = FrameSource(cfg)
    try:
        frame = source.frame(*random_pose(cfg, rng))
    finally:
        source.close()
    paths = figures.all_figures(frame.grey, frame.pyramid, model, Path(args.out))
    return {"model": str(path), "figures": {k: str(v) for k, v in paths.items()}}


def _print_summary(action: str, result: dict[str, Any]) -> None:
    from rich.console import Console

    def num(x: float | None) -> str:
        return "-" if x is None else f"{x:.4f}"

    console = Console()
    if action == "test-models":
        console.print("level  accuracy  ball balanced (weak model alone)")
        for k, row in result["levels"].items():
            console.print(f"{k:>5}  {num(row['accuracy'])}    {num(row['ball_balanced_accuracy'])}")
        console.print("acuity accuracy  ball balanced (sample of levels h..5)")
        for h, row in result["acuity"].items():
            console.print(f"{h:>5}  {num(row['accuracy'])}    {num(row['ball_balanced_accuracy'])}")
    elif action == "test-gaussians":
        console.print(f"chi2(3) quantiles: {result['chi2_3']}")
        for k, row in result["levels"].items():
            console.print(f"level {k}: mean ln p {row['mean_loglik']:.3f}, inside {row['inside']}")
    else:
        console.print_json(json.dumps(result))
