"""A match between the world and a player, played in lockstep (:mod:`aifpong.lockstep`).

:func:`simulate` plays an agent against the world for a number of serves and reports hits,
misses and the score; the same seed gives the same result. The agent is a baseline
(random, tracker, intercept) or ``aif``: the active inference levels named by ``levels``
(sensory, proprio, intero; by default the whole hierarchy the evidence allows), which also
reports ``ball_rmse_m`` (level 3's believed ball position against the truth) and, with the
sensory level, ``gaze_on_ball_rate``. The taps measure a run from what the cores publish.
:data:`VARIANTS` names the players ``aifpong sim --compare`` puts side by side, and
:func:`run_variant` plays one of them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from aifpong.lockstep import DUE_TOLERANCE, Lockstep
from shared import world
from shared.config import Config, ConfigError
from shared.messages import (
    InteroBelief,
    Message,
    PhysicsEvent,
    PhysicsState,
    ProprioBelief,
    SensoryBelief,
    encode,
)
from shared.service import Core

# Slack added to the longest possible rally when bounding a run's sim time.
RALLY_SLACK_S = 5.0
SEED_MAX = 2**31 - 1


AIF_AGENT = "aif"
# The agent levels that exist, bottom-up; `--levels` picks among them.
LEVELS = ("sensory", "proprio", "intero")
VISIONS = ("oracle", "fovea")


def with_seed(cfg: Config, seed: int) -> Config:
    """cfg with physics.seed = seed, baseline.seed = seed + 1 and proprio.oracle_seed =
    seed + 2 (mod 2^31)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise ConfigError(f"seed {seed!r} must be an integer in [0, {SEED_MAX}]")
    return dataclasses.replace(
        cfg,
        physics=dataclasses.replace(cfg.physics, seed=seed),
        baseline=dataclasses.replace(cfg.baseline, seed=(seed + 1) % (SEED_MAX + 1)),
        proprio=dataclasses.replace(cfg.proprio, oracle_seed=(seed + 2) % (SEED_MAX + 1)),
    )


def parse_levels(text: str | None, evidence: str = "oracle") -> tuple[str, ...]:
    """``sensory,proprio`` -> the named levels in bottom-up order. None: the whole
    hierarchy the evidence allows (fovea: every level; oracle: proprio and intero, the
    sensory level having nothing to do)."""
    if text is None:
        return LEVELS if evidence == "fovea" else ("proprio", "intero")
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in LEVELS]
    if unknown or not names:
        raise ConfigError(
            f"--levels {text!r}: unknown or empty ({', '.join(unknown) or 'none given'}); "
            f"levels that exist: {', '.join(LEVELS)}"
        )
    if "proprio" not in names:
        raise ConfigError("--levels must include proprio: it is the level that moves the paddle")
    if evidence == "fovea" and "sensory" not in names:
        raise ConfigError("--vision fovea needs the sensory level (--levels sensory,proprio)")
    return tuple(n for n in LEVELS if n in names)


GAZE_GRID_LEVEL = 3  # level 2's grid (16 x 32 cells of 8 x 8 px)


class GazeTap:
    """A tap: the fraction of fixations whose acuity block held the true ball.

    On each ``sensory/belief`` (published as a fixation ends), the true ball's centre at
    that instant is tested against the block of the fixation's (L, h), a closed box: a
    centre on a block's edge lies in the blocks on both sides (the ball resting at the
    table's centre sits on the corner of four, and straddles them all).
    """

    def __init__(self) -> None:
        from shared import geometry as geo

        self.ball: np.ndarray | None = None
        self.fixations = self.on_ball = 0
        self._edges = geo.grid_edges_world(GAZE_GRID_LEVEL)
        self._cols = geo.level_shape(GAZE_GRID_LEVEL)[1]

    def __call__(self, topic: str, msg: Message) -> None:
        if isinstance(msg, PhysicsState):
            self.ball = msg.ball[:2].copy()
        elif isinstance(msg, SensoryBelief) and self.ball is not None:
            self.fixations += 1
            self.on_ball += self.holds(msg.fixation, msg.acuity, self.ball)

    def holds(self, L: int, h: int, ball: np.ndarray) -> bool:
        """Whether the ball's centre lies in block_h(L), edges included."""
        from services.sensory.mdp import BLOCK_CELLS

        size = BLOCK_CELLS[h - 1]
        row, col = divmod(int(L), self._cols)
        r0, c0 = (row // size) * size, (col // size) * size
        x_edges, y_edges = self._edges
        xs, ys = x_edges[[c0, c0 + size]], y_edges[[r0, r0 + size]]
        eps = 1e-9
        return bool(
            xs.min() - eps <= ball[0] <= xs.max() + eps
            and ys.min() - eps <= ball[1] <= ys.max() + eps
        )

    def rate(self) -> float | None:
        return self.on_ball / self.fixations if self.fixations else None


class BallError:
    """A tap: level 3's believed ball position against the world's, at the same sim time.

    RMSE = sqrt(mean over beliefs of |(bx, by)_believed - (bx, by)_true|^2), over every
    belief and over those while the ball is in play.
    """

    def __init__(self) -> None:
        self.truth: tuple[float, np.ndarray, bool] | None = None
        self.sq = [0.0, 0.0]  # all, in play
        self.n = [0, 0]

    def __call__(self, topic: str, msg: Message) -> None:
        if isinstance(msg, PhysicsState):
            self.truth = (msg.t, msg.ball[:2].copy(), msg.in_play)
        elif isinstance(msg, ProprioBelief) and self.truth is not None:
            t, ball, in_play = self.truth
            if abs(msg.t - t) > DUE_TOLERANCE * max(1.0, abs(t)):
                return
            err = float(np.sum((msg.mean[:2] - ball) ** 2))
            for i in (0, 1) if in_play else (0,):
                self.sq[i] += err
                self.n[i] += 1

    def rmse(self, in_play: bool = False) -> float | None:
        i = int(in_play)
        return math.sqrt(self.sq[i] / self.n[i]) if self.n[i] else None


LEARNING_WINDOW = 50  # rallies in the first and last windows of a learning curve
# How long (s) before each crossing of the paddle line the target in force is judged: about
# the time the paddle needs to cover half its length at the default speed limit, so a
# target right only later is one the paddle could not have followed.
TARGET_LEAD_S = 0.3


def line_crossings(
    t: np.ndarray, x: np.ndarray, y: np.ndarray, line: float
) -> tuple[np.ndarray, np.ndarray]:
    """Where the ball, moving toward the player, reached the paddle line x = line: the
    consecutive samples with x_i > line >= x_(i+1), the crossing's time and y interpolated
    linearly between the two, w = (x_i - line) / (x_i - x_(i+1)), t_c = t_i + w (t_(i+1) -
    t_i), y_c likewise."""
    i = np.flatnonzero((x[:-1] > line) & (x[1:] <= line))
    w = (x[i] - line) / (x[i] - x[i + 1])
    return t[i] + w * (t[i + 1] - t[i]), y[i] + w * (y[i + 1] - y[i])


def errors_before(
    t_c: np.ndarray,
    y_c: np.ndarray,
    target_t: np.ndarray,
    target_y: np.ndarray,
    lead: float = TARGET_LEAD_S,
) -> np.ndarray:
    """|y*(t_c - lead) - y_c| per crossing, y* the newest target at or before t_c - lead
    (target_t sorted); NaN where none was yet in force."""
    out = np.full(len(t_c), np.nan)
    if not len(target_t):
        return out
    i = np.searchsorted(target_t, np.asarray(t_c) - lead + DUE_TOLERANCE, side="right") - 1
    ok = i >= 0
    out[ok] = np.abs(np.asarray(target_y)[i[ok]] - np.asarray(y_c)[ok])
    return out


class TargetTap:
    """A tap: the paddle targets against where the ball crossed the paddle line
    (:func:`line_crossings` of physics/state): level 3's target in force (proprio/belief's
    y_star) and level 4's own (intero/belief's y_star), each judged TARGET_LEAD_S before
    every crossing (:func:`errors_before`), against the crossing y_c and against the
    reachable crossing clip(y_c, -travel, travel): a target is a place for the paddle's
    centre, which stops at +-travel, so a ball crossing beyond it (met by the paddle's end)
    leaves |y_c| - travel of error that no target can remove."""

    def __init__(self, line: float, travel: float) -> None:
        self.line, self.travel = line, travel
        self.ball: list[tuple[float, float, float]] = []  # (t, x, y)
        self.targets: dict[str, list[tuple[float, float]]] = {"proprio": [], "intero": []}

    def __call__(self, topic: str, msg: Message) -> None:
        if isinstance(msg, PhysicsState):
            self.ball.append((msg.t, float(msg.ball[0]), float(msg.ball[1])))
        elif isinstance(msg, ProprioBelief):
            self.targets["proprio"].append((msg.t, msg.y_star))
        elif isinstance(msg, InteroBelief):
            self.targets["intero"].append((msg.t, msg.y_star))

    def summary(self) -> dict[str, float | int | None]:
        """target_error_m_p50 / _p90 (level 3's), l4_target_error_m_p50 / _p90 (level 4's),
        and the same against the reachable crossing (target_reach_error_m_*,
        l4_target_reach_error_m_*), over the crossings where each had a target in force;
        crossings counted, and those beyond the paddle centre's travel."""
        b = np.asarray(self.ball, dtype=float).reshape(-1, 3)
        t_c, y_c = line_crossings(b[:, 0], b[:, 1], b[:, 2], self.line)
        reach = np.clip(y_c, -self.travel, self.travel)
        out: dict[str, float | int | None] = {
            "crossings": len(t_c),
            "crossings_beyond_travel": int(np.count_nonzero(reach != y_c)),
        }
        for level, key in (("", "proprio"), ("l4_", "intero")):
            y = np.asarray(self.targets[key], dtype=float).reshape(-1, 2)
            for name, truth in (("target_error_m", y_c), ("target_reach_error_m", reach)):
                err = errors_before(t_c, truth, y[:, 0], y[:, 1])
                err = err[np.isfinite(err)]
                for q in (50, 90):
                    value = float(np.percentile(err, q)) if len(err) else None
                    out[f"{level}{name}_p{q}"] = value
        return out


class RallyTap:
    """A tap: the player's hits in each finished rally (``physics/event``: the player's hits
    between a serve and the point or timeout that ends its rally)."""

    def __init__(self) -> None:
        self.hits: list[int] = []
        self._current = 0

    def __call__(self, topic: str, msg: Message) -> None:
        if not isinstance(msg, PhysicsEvent):
            return
        if msg.kind == "hit" and msg.side == "player":
            self._current += 1
        elif msg.kind in ("point", "timeout"):
            self.hits.append(self._current)
            self._current = 0

    def window_means(self, k: int = LEARNING_WINDOW) -> tuple[float | None, float | None]:
        """Mean hits per rally over the first k and the last k rallies (fewer if fewer)."""
        if not self.hits:
            return None, None
        return float(np.mean(self.hits[:k])), float(np.mean(self.hits[-k:]))


def player_line(cfg: Config) -> float:
    """The player's paddle line: the ball centre's x at contact with its face."""
    from services.baseline.core import player_line_x

    return player_line_x(cfg.physics.player_x)


def agent_cores(
    cfg: Config, agent: str, levels: Sequence[str], vision_model: Any = None
) -> list[Core]:
    """The cores that play for the player: one baseline, or the active inference levels
    bottom-up (the sensory level brings the camera, its eye, and the weak models:
    ``vision_model``, else the default model, trained first if need be)."""
    if agent != AIF_AGENT:
        from services.baseline.core import BaselineCore

        return [BaselineCore(cfg, agent)]
    from services.proprio.core import ProprioCore

    cores: list[Core] = []
    if "sensory" in levels:
        from aifpong.vision import ensure_default_model
        from services.camera.core import CameraCore
        from services.sensory.core import SensoryCore

        model = vision_model if vision_model is not None else ensure_default_model(cfg)
        cores += [CameraCore(cfg), SensoryCore(cfg, model)]
    if "proprio" in levels:
        cores.append(ProprioCore(cfg))
    if "intero" in levels:
        from services.intero.core import InteroCore

        cores.append(InteroCore(cfg))
    return cores


def simulate(
    cfg: Config,
    agent: str,
    serves: int,
    seed: int,
    progress: bool = False,
    levels: Sequence[str] | None = None,
    vision_model: Any = None,
    record: str | os.PathLike | None = None,
    wire: bool = False,
) -> dict[str, Any]:
    """Play ``serves`` complete rallies of an agent against the world (``aif``: the
    ``levels`` given, checked against proprio.evidence by :func:`parse_levels`; None: the
    whole hierarchy that evidence allows).

    Returns hits (player returns), misses (balls past the player's goal line), hit_rate =
    hits / (hits + misses) (None without either), the score, mean player hits per rally,
    timeouts, sim and wall seconds; for ``aif`` also the levels, the evidence,
    ball_rmse_m and, with the sensory level, gaze_on_ball_rate. Same seed, same result
    (wall_seconds apart). ``record``: write every published message to this MCAP file
    (:class:`RecordTap`), summarised under ``record`` in the result. ``wire``: carry
    every message as encoded bytes (:class:`Lockstep`; the same result, slower).
    """
    from services.physics.core import PhysicsCore

    if serves < 1:
        raise ValueError("serves must be at least 1")
    cfg = with_seed(cfg, seed)
    levels = parse_levels(None if levels is None else ",".join(levels), cfg.proprio.evidence)
    physics = PhysicsCore(cfg)
    players = agent_cores(cfg, agent, levels, vision_model)
    ball_error, gaze, rallies = BallError(), GazeTap(), RallyTap()
    targets = TargetTap(player_line(cfg), world.PADDLE_HALF_Y)
    taps: list[Callable[[str, Message], None]] = [rallies]
    taps += [ball_error, gaze, targets] if agent == AIF_AGENT else []
    recording = None
    if record is not None:
        run = {"agent": agent, "seed": str(seed), "serves": str(serves)}
        if agent == AIF_AGENT:
            run.update(levels=",".join(levels), evidence=cfg.proprio.evidence)
        recording = RecordTap(record, cfg, run)
        taps.append(recording)
    sched = Lockstep([physics, *players], taps=taps, wire=wire)
    p = cfg.physics
    t_max = serves * (p.rally_timeout_s + p.serve_delay_s + RALLY_SLACK_S)
    start = time.perf_counter()
    try:
        with _Progress(progress, serves) as advance:
            while physics.rallies_done < serves and sched.t < t_max:
                if recording is not None:
                    recording.now(sched.next_time())  # the instant the step runs at
                sched.step()
                advance(physics.rallies_done)
    finally:
        if recording is not None:
            recording.close()
    wall = time.perf_counter() - start
    for core in players:
        close = getattr(core, "close", None)  # a level that keeps what it learned
        if close is not None:
            close()
    result = _summary(physics, agent, seed, serves, wall, sched)
    first, last = rallies.window_means()
    result.update(
        hits_per_rally_first50=first,
        hits_per_rally_last50=last,
        hits_per_rally=rallies.hits,
    )
    if agent == AIF_AGENT:
        result.update(
            levels=list(levels),
            evidence=cfg.proprio.evidence,
            naive="intero" in levels and cfg.intero.naive,
            ball_rmse_m=ball_error.rmse(),
            ball_rmse_in_play_m=ball_error.rmse(in_play=True),
            gaze_on_ball_rate=gaze.rate(),
            fixations=gaze.fixations,
            agent_stats={core.name: core.extra_stats() for core in players},
            **targets.summary(),
        )
    if recording is not None:
        result["record"] = recording.recorder.summary()
    return result


class RecordTap:
    """A tap that writes every published message to an MCAP recording (aifpong.recording),
    encoded as the bus would carry it, with the scheduler's sim time (ns) as log time; the
    recording's metadata holds the run and its whole configuration."""

    def __init__(self, path: str | os.PathLike, cfg: Config, run: dict[str, str]) -> None:
        from aifpong.recording.files import Recorder

        meta = {"source": "sim", "clock": "sim", **run, "config": json.dumps(cfg.to_dict())}
        self.recorder = Recorder(path, cfg.bus.prefix, meta)
        self._now_ns = 0

    def now(self, t: float) -> None:
        """Set the sim time (s) the next messages are published at."""
        self._now_ns = round(t * 1e9)

    def __call__(self, topic: str, msg: Message) -> None:
        self.recorder.write(topic, encode(msg), self._now_ns)

    def close(self) -> None:
        self.recorder.close()


def _summary(
    physics: Any, agent: str, seed: int, serves: int, wall: float, sched: Lockstep
) -> dict[str, Any]:
    stats = physics.extra_stats()
    done = physics.rallies_done
    return {
        "agent": agent,
        "seed": seed,
        "serves": done,
        "serves_asked": serves,
        "hits": stats["hits"],
        "touches": stats["touches"],
        "misses": stats["misses"],
        "hit_rate": stats["hit_rate"],
        "score": {"player": stats["score"][0], "opponent": stats["score"][1]},
        "mean_hits_per_rally": stats["hits"] / done if done else None,
        "timeouts": stats["timeouts"],
        "opponent_hits": stats["opponent_hits"],
        "opponent_misses": stats["opponent_misses"],
        "sim_seconds": physics.time,
        "steps": physics.step_count,
        "messages": sum(c.published for c in sched.counts.values()),
        "wall_seconds": wall,
    }


class _Progress:
    """A rich progress bar of completed serves on stderr (or nothing)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self._bar: Any = None
        self._task: Any = None
        self._shown = -1

    def __enter__(self) -> Callable[[int], None]:
        if self.enabled:
            from rich.console import Console
            from rich.progress import Progress

            self._bar = Progress(console=Console(stderr=True), transient=True)
            self._bar.start()
            self._task = self._bar.add_task("serves", total=self.total)
        return self.advance

    def advance(self, done: int) -> None:
        if self._bar is not None and done != self._shown:
            self._shown = done
            self._bar.update(self._task, completed=done)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()


# --- the --compare variants -------------------------------------------------------------

# --compare: name -> (agent, level 3's evidence, levels, naive level 4), on the same serves.
VARIANTS: dict[str, tuple[str, str, tuple[str, ...], bool]] = {
    "random": ("random", "oracle", (), False),
    "tracker": ("tracker", "oracle", (), False),
    "intercept": ("intercept", "oracle", (), False),
    "aif-oracle-no-intero": (AIF_AGENT, "oracle", ("proprio",), False),
    "aif-oracle": (AIF_AGENT, "oracle", ("proprio", "intero"), False),
    "aif-fovea-no-intero": (AIF_AGENT, "fovea", ("sensory", "proprio"), False),
    "aif-fovea": (AIF_AGENT, "fovea", LEVELS, False),
    "aif-fovea-naive": (AIF_AGENT, "fovea", LEVELS, True),
}


def run_variant(cfg: Config, name: str, serves: int, seed: int) -> dict[str, Any]:
    """One --compare variant's simulate() result (a top-level function: worker processes
    run it). Level 4 starts from the rules' counts (flat when naive), never from a file,
    and writes none: the variants are what their names say, and would overwrite each
    other's file."""
    agent, evidence, levels, naive = VARIANTS[name]
    cfg = dataclasses.replace(
        cfg,
        proprio=dataclasses.replace(cfg.proprio, evidence=evidence),
        intero=dataclasses.replace(cfg.intero, naive=False, load_counts="", save_counts=""),
    )
    if naive:
        cfg = naive_agent(cfg)
    return simulate(cfg, agent, serves, seed, levels=levels or ("proprio",))


def naive_agent(cfg: Config) -> Config:
    """cfg for an agent that learns the game from scratch (``--naive``): level 4's counts
    start flat (intero.naive) and level 3 steers by level 4 alone while it speaks
    (proprio.fuse_prediction off: level 3's own prediction of the crossing does not
    steer, so where the paddle stands is what level 4 has learned)."""
    return dataclasses.replace(
        cfg,
        intero=dataclasses.replace(cfg.intero, naive=True),
        proprio=dataclasses.replace(cfg.proprio, fuse_prediction=False),
    )
