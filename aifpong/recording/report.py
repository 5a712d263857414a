"""`aifpong report IN.mcap --out DIR`: figures of a recorded match and an index.html.

The pure core, :func:`build_report`, takes (key, log time, message) triples, as
``aifpong.recording.files.read_messages`` yields them or a Lockstep tap collects them; it keeps
what the figures need, topic by topic (images and q(B) maps thinned in time, so a long
recording fits in memory), then draws PNG figures with matplotlib (Agg) and writes an
``index.html`` that shows each with a caption (what it shows, the quantity, its units) and
a table of summary numbers. The time axis is every message's own sim time ``msg.t``.

A figure is drawn only when the topics it needs are in the recording and hold enough to
draw; otherwise it is skipped and the index says which topic was missing (never an empty
figure). The figures:

1. ``ball_belief``: level 3's believed ball position against the truth;
2. ``scan_path``: level 2's fixations over a camera frame, a few seconds of them;
3. ``q_ball``: level 2's q(B) over the 16 x 32 grid at several times, the true cell marked;
4. ``efe``: expected free energy of level 2 and level 4, level 4's policy posterior;
5. ``free_energy``: the variational free energy of levels 3 and 4;
6. ``paddle_target``: the paddle target y* against where the ball crossed the paddle line;
7. ``events``: serves, hits, points and timeouts over time;
8. ``learning_curve``: the player's hits per rally (the sim's own learning-curve figure).
"""

from __future__ import annotations

import argparse
import dataclasses
import html
import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: never a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize, PowerNorm
from matplotlib.lines import Line2D

from shared import geometry as geo
from shared.config import Config, load_config
from shared.messages import (
    Frame,
    InteroBelief,
    Message,
    PhysicsEvent,
    PhysicsState,
    ProprioBelief,
    SensoryBelief,
)

STATE, EVENT, FRAME = "physics/state", "physics/event", "camera/frame"
SENSORY, PROPRIO, INTERO = "sensory/belief", "proprio/belief", "intero/belief"
# The topics the report reads, and the schema each must carry.
TOPICS: dict[str, type[Message]] = {
    STATE: PhysicsState,
    EVENT: PhysicsEvent,
    FRAME: Frame,
    SENSORY: SensoryBelief,
    PROPRIO: ProprioBelief,
    INTERO: InteroBelief,
}
FRAME_KEEP_S = 0.5  # keep one camera image per this much sim time
QMAP_KEEP_S = 0.1  # keep one q(B) map per this much sim time
SCAN_WINDOW_S = 2.0  # the scan path's window
DETAIL_S = 60.0  # the span of the figures that follow single rallies
SNAPSHOTS = 8  # q(B) panels
GRID_K = 3  # level 2's grid: pyramid level 3, 16 x 32 cells
DPI = 120
PROGRESS_EVERY = 20_000  # messages between two progress lines while reading
SAME_T = 1e-6  # s: two sim times this close are the same instant
HIT_MATCH_S = 0.15  # s: a player hit this close to a crossing makes it a return
Progress = Callable[[str], None]


class Skip(Exception):
    """A figure that cannot be drawn from this recording; the message says why."""


class ReportInputError(Exception):
    """A recording, --keys or --out the report cannot use (exit status 2)."""


# --- what the figures need, gathered topic by topic ---------------------------------------


@dataclasses.dataclass
class Column:
    """Rows of one topic: a list per field while gathering, arrays once finished."""

    rows: dict[str, list] = dataclasses.field(default_factory=dict)

    def add(self, **values: Any) -> None:
        for name, value in values.items():
            self.rows.setdefault(name, []).append(value)

    def finish(self) -> dict[str, np.ndarray]:
        """Every field as an array, rows in the order of sim time t (a stable sort)."""
        order = np.argsort(np.asarray(self.rows["t"], dtype=float), kind="stable")
        return {name: _stack(values, order) for name, values in self.rows.items()}


def _stack(values: list, order: np.ndarray) -> np.ndarray:
    if values and isinstance(values[0], np.ndarray) and values[0].ndim:
        shapes = {v.shape for v in values}
        if len(shapes) > 1:  # e.g. g_best of varying length: pad with NaN
            width = max(v.shape[0] for v in values)
            values = [
                np.pad(v.astype(float), (0, width - len(v)), constant_values=np.nan) for v in values
            ]
    return np.asarray(values)[order]


def _keep(times: list, t: float, spacing: float) -> bool:
    """Whether a thinned series takes a sample at t: none kept yet within spacing before."""
    return not times or t >= times[-1] + spacing - SAME_T


class Gatherer:
    """Takes messages one by one and keeps, per topic, the fields the figures use."""

    def __init__(self, keys: Iterable[str] | None = None) -> None:
        self.keys = set(TOPICS if keys is None else keys)
        self.columns = {key: Column() for key in TOPICS}
        self.images: list[np.ndarray] = []  # thinned camera frames
        self.image_t: list[float] = []
        self.qmaps: list[np.ndarray] = []  # thinned q(B) maps
        self.qmap_t: list[float] = []
        self.events: list[PhysicsEvent] = []
        self.counts: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self.ignored = 0
        self.t_range = [math.inf, -math.inf]
        from aifpong.match import BallError  # the sim's own measure, fed the same messages

        self.ball_error = BallError()

    def add(self, key: str, msg: Message) -> None:
        """One message: kept when its key is a report topic carrying that topic's schema."""
        schema = TOPICS.get(key)
        if schema is None or key not in self.keys or not isinstance(msg, schema):
            self.ignored += 1
            return
        self.counts[key] += 1
        self.t_range = [min(self.t_range[0], msg.t), max(self.t_range[1], msg.t)]
        self.ball_error(key, msg)
        getattr(self, "_" + key.replace("/", "_"))(msg)

    def _physics_state(self, m: PhysicsState) -> None:
        self.columns[STATE].add(
            t=m.t, ball=m.ball.copy(), player=m.player.copy(), in_play=bool(m.in_play)
        )

    def _physics_event(self, m: PhysicsEvent) -> None:
        self.events.append(m)
        self.columns[EVENT].add(t=m.t, kind=m.kind, side=m.side)

    def _camera_frame(self, m: Frame) -> None:
        self.columns[FRAME].add(t=m.t)
        if _keep(self.image_t, m.t, FRAME_KEEP_S):
            self.images.append(m.image.copy())
            self.image_t.append(m.t)

    def _sensory_belief(self, m: SensoryBelief) -> None:
        kept = _keep(self.qmap_t, m.t, QMAP_KEEP_S)
        if kept:
            self.qmaps.append(m.q_ball.copy())
            self.qmap_t.append(m.t)
        self.columns[SENSORY].add(
            t=m.t,
            fixation=m.fixation,
            acuity=m.acuity,
            target=m.target.copy(),
            eye=m.eye.copy(),
            g_best=m.g_best.copy(),
            block_lo=m.block_lo.copy(),
            block_hi=m.block_hi.copy(),
            qmap=len(self.qmaps) - 1 if kept else -1,  # its row in qmaps, -1: not kept
        )

    def _proprio_belief(self, m: ProprioBelief) -> None:
        self.columns[PROPRIO].add(
            t=m.t,
            mean=m.mean.copy(),
            var=np.diag(m.cov).copy(),
            y_star=m.y_star,
            source=m.target_source,
            free_energy=m.free_energy,
        )

    def _intero_belief(self, m: InteroBelief) -> None:
        self.columns[INTERO].add(
            t=m.t,
            G=m.G.copy(),
            q_pi=m.q_pi.copy(),
            y_star=m.y_star,
            y_star_var=m.y_star_var,
            free_energy=m.free_energy,
            outcome=m.outcome,
        )

    def finish(self, cfg: Config, run: dict[str, str]) -> Data:
        """The gathered series as arrays; a topic without messages is None."""
        series = {
            key: col.finish() if self.counts[key] else None for key, col in self.columns.items()
        }
        return Data(
            series=series,
            images=np.asarray(self.images),
            image_t=np.asarray(self.image_t, dtype=float),
            qmaps=np.asarray(self.qmaps),
            events=sorted(self.events, key=lambda e: e.t),  # stable: ties keep their order
            counts=dict(self.counts),
            keys=frozenset(self.keys),
            ignored=self.ignored,
            t_range=tuple(self.t_range) if self.t_range[0] <= self.t_range[1] else (0.0, 0.0),
            cfg=cfg,
            run=run,
            rmse={
                "ball_rmse_m": self.ball_error.rmse(),
                "ball_rmse_in_play_m": self.ball_error.rmse(in_play=True),
            },
        )


@dataclasses.dataclass(frozen=True)
class Data:
    """What the figures draw from: per topic a dict of arrays (None when absent)."""

    series: dict[str, dict[str, np.ndarray] | None]
    images: np.ndarray
    image_t: np.ndarray
    qmaps: np.ndarray
    events: list[PhysicsEvent]
    counts: dict[str, int]
    keys: frozenset[str]
    ignored: int
    t_range: tuple[float, float]
    cfg: Config
    run: dict[str, str]  # what the recording says of its run (agent, seed, levels, ...)
    rmse: dict[str, float | None]  # level 3's ball RMSE, all and in play (match.BallError)

    def get(self, key: str) -> dict[str, np.ndarray] | None:
        return self.series[key]

    def need(self, key: str) -> dict[str, np.ndarray]:
        """A topic's series, or Skip naming it."""
        found = self.series[key]
        if found is None:
            raise Skip(self.absent(key))
        return found

    def absent(self, key: str) -> str:
        """Why a topic has no messages: left out by --keys, or not in the recording."""
        if key not in self.keys:
            return f"{key} not among --keys"
        return f"no {key} messages in the recording"

    def line_x(self) -> float:
        """The ball centre's x at contact with the player's paddle face (the paddle line):
        physics.player_x + paddle half thickness + ball radius."""
        from services.baseline.core import player_line_x

        return player_line_x(self.cfg.physics.player_x)


def truth_at(state: dict[str, np.ndarray], t: np.ndarray) -> np.ndarray:
    """Row of the newest state at or before each time t (0 before the first)."""
    return np.clip(np.searchsorted(state["t"], t + SAME_T, side="right") - 1, 0, None)


def same_instant(state: dict[str, np.ndarray], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of the times t with a state at that very sim time, those states' rows)."""
    rows = truth_at(state, t)
    return np.abs(state["t"][rows] - t) <= SAME_T, rows


# --- derived quantities ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Crossings:
    """Where the ball, moving toward the player, reached the paddle line: sim times (s), y
    (m), and whether the player returned it (a player hit within HIT_MATCH_S)."""

    t: np.ndarray
    y: np.ndarray
    returned: np.ndarray


def crossings(data: Data) -> Crossings:
    """From physics/state: consecutive states with x_i > x_line >= x_(i+1) (the ball's
    centre reaching the paddle line, the contact line of the player's face), the crossing
    time and y interpolated linearly between the two."""
    from aifpong.match import line_crossings

    state = data.need(STATE)
    tc, yc = line_crossings(state["t"], state["ball"][:, 0], state["ball"][:, 1], data.line_x())
    hits = np.array([e.t for e in data.events if e.kind == "hit" and e.side == "player"])
    returned = np.array(
        [bool(hits.size) and bool(np.min(np.abs(hits - c)) <= HIT_MATCH_S) for c in tc], dtype=bool
    )
    return Crossings(tc, yc, returned)


def out_of_play_spans(data: Data) -> list[tuple[float, float]]:
    """Sim-time spans in which physics/state says the ball is not in play."""
    state = data.get(STATE)
    if state is None:
        return []
    t, off = state["t"], ~state["in_play"]
    edges = np.flatnonzero(np.diff(np.r_[False, off, False].astype(int)))
    starts, stops = edges[::2], edges[1::2] - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, stops, strict=True)]


def shade_out_of_play(ax: plt.Axes, data: Data, label: bool = False) -> None:
    """Grey spans where the ball was not in play (between a point and the next serve)."""
    for i, (a, b) in enumerate(out_of_play_spans(data)):
        ax.axvspan(
            a,
            b,
            color="0.85",
            zorder=0,
            lw=0,
            label="ball not in play" if label and not i else None,
        )


# --- the summary numbers ---------------------------------------------------------------------


def summary(data: Data) -> dict[str, Any]:
    """Duration, the game's counts, ball RMSE, gaze on ball, target error (None when absent)."""
    t0, t1 = data.t_range
    out: dict[str, Any] = {"duration_s": t1 - t0, "t_start_s": t0, "t_end_s": t1}
    out.update(game_counts(data))
    out.update(ball_rmse(data))
    out["gaze_on_ball_rate"] = gaze_on_ball(data)
    out.update(target_errors(data))
    return out


def game_counts(data: Data) -> dict[str, Any]:
    """From physics/event: serves; player hits; misses (points won by the opponent, the ball
    past the player's goal line); hit_rate = hits / (hits + misses); the opponent's; the
    final score."""
    if data.get(EVENT) is None:
        return {"hits": None, "misses": None, "hit_rate": None}

    def n(kind: str, side: str | None = None) -> int:
        return sum(e.kind == kind and (side is None or e.side == side) for e in data.events)

    hits, misses = n("hit", "player"), n("point", "opponent")
    last = data.events[-1]
    return {
        "serves": n("serve"),
        "hits": hits,
        "misses": misses,
        "hit_rate": hits / (hits + misses) if hits + misses else None,
        "opponent_hits": n("hit", "opponent"),
        "opponent_misses": n("point", "player"),
        "timeouts": n("timeout"),
        "score": {"player": last.score_player, "opponent": last.score_opponent},
    }


def ball_rmse(data: Data) -> dict[str, float | None]:
    """Level 3's ball RMSE, all and in play, as the sim measures it (match.BallError: each
    belief against the physics/state of the same sim time)."""
    return dict(data.rmse)


def gaze_on_ball(data: Data) -> float | None:
    """Fraction of fixations whose acuity block held the true ball centre (the sim's
    GazeTap rule), the ball taken from the newest state at the belief's time."""
    state, sensory = data.get(STATE), data.get(SENSORY)
    if state is None or sensory is None:
        return None
    from aifpong.match import GazeTap

    gaze = GazeTap()
    balls = state["ball"][truth_at(state, sensory["t"]), :2]
    held = [
        gaze.holds(int(L), int(h), b)
        for L, h, b in zip(sensory["fixation"], sensory["acuity"], balls, strict=True)
    ]
    return float(np.mean(held))


def target_errors(data: Data) -> dict[str, Any]:
    """Mean |y*(t_c) - y_c| over the crossings of the paddle line (m), y* of level 3 and of
    level 4 (the newest belief at or before each crossing); the p50 and p90 of |y*(t_c -
    lead) - y_c|, the target in force match.TARGET_LEAD_S before (as ``sim --json`` reports
    them); and the crossings counted."""
    from aifpong.match import errors_before

    out: dict[str, Any] = {"crossings": None, "y_star_error_m": None, "intero_y_star_error_m": None}
    for prefix in ("target_error_m", "l4_target_error_m"):
        out.update({f"{prefix}_p50": None, f"{prefix}_p90": None})
    if data.get(STATE) is None:
        return out
    c = crossings(data)
    out["crossings"] = len(c.t)
    for name, prefix, key in (
        ("y_star_error_m", "target_error_m", PROPRIO),
        ("intero_y_star_error_m", "l4_target_error_m", INTERO),
    ):
        s = data.get(key)
        if s is not None and len(c.t):
            y = s["y_star"][truth_at(s, c.t)]
            out[name] = float(np.mean(np.abs(y - c.y)))
            err = errors_before(c.t, c.y, s["t"], s["y_star"])
            err = err[np.isfinite(err)]
            if len(err):
                out[f"{prefix}_p50"] = float(np.percentile(err, 50))
                out[f"{prefix}_p90"] = float(np.percentile(err, 90))
    return out


# --- the figures -----------------------------------------------------------------------------


def _save(fig: plt.Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _time_limits(data: Data, span: tuple[float, float] | None = None) -> tuple[float, float]:
    """Sim time limits of span (default: the whole recording) with 1 % margins."""
    t0, t1 = span or data.t_range
    pad = 0.01 * max(t1 - t0, 1e-3)
    return t0 - pad, t1 + pad


def _time_axes(ax: plt.Axes, data: Data, span: tuple[float, float] | None = None) -> None:
    """Sim time on x over span (default: the whole recording), a light grid."""
    ax.set_xlim(*_time_limits(data, span))
    ax.grid(alpha=0.3)


def _blank_colorbar(fig: plt.Figure, ax: plt.Axes) -> None:
    """An empty colourbar slot beside a line plot, so it lines up with image panels."""
    bar = fig.colorbar(ScalarMappable(), ax=ax)
    bar.ax.set_visible(False)


def detail_span(data: Data) -> tuple[float, float]:
    """The first DETAIL_S of the recording: the span of the figures that follow single
    rallies (a whole long match would squeeze them into a smear)."""
    t0, t1 = data.t_range
    return t0, min(t1, t0 + DETAIL_S)


def _span_suffix(data: Data, span: tuple[float, float]) -> str:
    """' (the first 60 s of 72 s)' for a title when span is not the whole recording."""
    note = _span_note(data, span)
    return f" ({note})" if note else ""


def _span_note(data: Data, span: tuple[float, float]) -> str:
    if span[1] >= data.t_range[1]:
        return ""
    return f"the first {span[1] - span[0]:.0f} s of {data.t_range[1] - data.t_range[0]:.0f} s"


def fig_ball_belief(data: Data, path: Path) -> str:
    """Level 3's ball position: the posterior mean mu_x, mu_y with mu +- 2 sigma (sigma =
    sqrt of cov's diagonal) against the true ball (physics/state), and the distance between
    them, |mu - b| = sqrt((mu_x - b_x)^2 + (mu_y - b_y)^2)."""
    belief, state = data.need(PROPRIO), data.get(STATE)
    t, mean, sd = belief["t"], belief["mean"], np.sqrt(belief["var"])
    span = detail_span(data)
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True, layout="constrained")
    limits = (geo.FIELD_HALF_X, geo.FIELD_HALF_Y)
    for i, (ax, name) in enumerate(zip(axes[:2], ("x", "y"), strict=True)):
        shade_out_of_play(ax, data, label=i == 0)
        ax.fill_between(
            t,
            mean[:, i] - 2 * sd[:, i],
            mean[:, i] + 2 * sd[:, i],
            color="C0",
            alpha=0.25,
            lw=0,
            label="belief ± 2 sd",
        )
        ax.plot(t, mean[:, i], color="C0", lw=1.2, label="belief mean")
        if state is not None:
            ax.plot(state["t"], state["ball"][:, i], color="k", lw=0.8, ls="--", label="true ball")
        ax.set_ylim(-1.1 * limits[i], 1.1 * limits[i])
        ax.set_ylabel(f"ball {name} (m)")
        _time_axes(ax, data, span)
    axes[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=8, ncol=4, frameon=False)
    fig.suptitle(
        "level 3 (proprio/belief): believed ball position against the truth"
        + _span_suffix(data, span)
    )
    _draw_ball_error(axes[2], data, belief, state, span)
    axes[2].set_xlabel("sim time t (s)")
    _save(fig, path)
    notes = [_span_note(data, span)]
    notes.append("" if state is not None else f"truth not drawn: {data.absent(STATE)}")
    return "; ".join(n for n in notes if n)


def _draw_ball_error(
    ax: plt.Axes, data: Data, belief: dict, state: dict | None, span: tuple[float, float]
) -> None:
    """|mu - b| (cm; an exact zero, the ball at rest at the centre, left out of the log
    axis) and the belief's 2-sigma radius."""
    shade_out_of_play(ax, data)
    radius = 2 * np.sqrt(belief["var"][:, 0] + belief["var"][:, 1])
    ax.semilogy(
        belief["t"],
        radius * 100,
        color="C0",
        lw=0.8,
        alpha=0.7,
        label="belief's 2σ radius 2√(σx² + σy²)",
    )
    if state is not None:
        match, rows = same_instant(state, belief["t"])
        err = np.linalg.norm(belief["mean"][match, :2] - state["ball"][rows[match], :2], axis=1)
        ax.semilogy(
            belief["t"][match],
            np.where(err > 1e-6, err, np.nan) * 100,
            color="C3",
            lw=0.8,
            label="|belief - truth|",
        )
    ax.set_ylabel("distance (cm)")
    ax.legend(loc="upper right", fontsize=8)
    _time_axes(ax, data, span)


def _scan_window(data: Data, sensory: dict) -> tuple[float, float]:
    """SCAN_WINDOW_S of fixations centred on the first player hit (the gaze meeting the
    ball at the paddle), else on the middle of level 2's beliefs; inside the recording."""
    t = sensory["t"]
    hits = [e.t for e in data.events if e.kind == "hit" and e.side == "player"]
    centre = hits[0] if hits else 0.5 * (t[0] + t[-1])
    lo = min(max(centre - SCAN_WINDOW_S / 2, t[0]), max(t[-1] - SCAN_WINDOW_S, t[0]))
    return lo, lo + SCAN_WINDOW_S


def fig_scan_path(data: Data, path: Path) -> str:
    """Level 2's fixations over SCAN_WINDOW_S: each fixation's target L (the normalised
    eye target, drawn in world metres by shared.geometry.norm_to_world) coloured by sim
    time, marker size growing with the acuity h (1 fine ... 5 coarse), the block it looked
    at outlined, the believed eye path, and the true ball path coloured by the same time
    scale (same colour, same instant), over the camera frame nearest the window's centre."""
    sensory = data.need(SENSORY)
    data.need(FRAME)
    lo, hi = _scan_window(data, sensory)
    sel = (sensory["t"] >= lo) & (sensory["t"] <= hi)
    if not len(data.image_t) or not sel.any():
        raise Skip("no camera image or no fixation in the window")
    frame = int(np.argmin(np.abs(data.image_t - 0.5 * (lo + hi))))
    norm = Normalize(lo, hi)
    fig, ax = plt.subplots(figsize=(11, 5.9), layout="constrained")
    ax.imshow(data.images[frame], cmap="gray", extent=_world_extent(), vmin=0, vmax=255)
    _draw_blocks(ax, sensory, sel, norm)
    _draw_ball_path(ax, data, norm)
    ex, ey = geo.norm_to_world(sensory["eye"][sel, 0], sensory["eye"][sel, 1])
    ax.plot(ex, ey, color="w", lw=0.7, alpha=0.8, label="believed eye path")
    tx, ty = geo.norm_to_world(sensory["target"][sel, 0], sensory["target"][sel, 1])
    dots = ax.scatter(
        tx,
        ty,
        c=sensory["t"][sel],
        s=_marker_area(sensory["acuity"][sel]),
        cmap=SCAN_CMAP,
        norm=norm,
        edgecolors="w",
        linewidths=0.6,
        zorder=3,
    )
    fig.colorbar(dots, ax=ax, label="sim time t (s)", shrink=0.8)
    _scan_legend(ax, np.unique(sensory["acuity"][sel]))
    ax.set(
        xlabel="x (m)",
        ylabel="y (m)",
        xlim=(-geo.FIELD_HALF_X, geo.FIELD_HALF_X),
        ylim=(-geo.FIELD_HALF_Y, geo.FIELD_HALF_Y),
    )
    ax.set_title(
        f"level 2 scan path, t = {lo:.2f}-{hi:.2f} s ({int(sel.sum())} fixations), "
        f"over the camera frame at t = {data.image_t[frame]:.2f} s"
    )
    _save(fig, path)
    return ""


SCAN_CMAP = "plasma"


def _marker_area(acuity: np.ndarray) -> np.ndarray:
    """Marker area (pt^2) of a fixation target: growing with the acuity h (wider blocks)."""
    return 10.0 * np.asarray(acuity, dtype=float) ** 2


def _world_extent() -> list[float]:
    """imshow extent in world metres of a 128 x 256 frame (row 0 at y = +FIELD_HALF_Y)."""
    return [-geo.FIELD_HALF_X, geo.FIELD_HALF_X, -geo.FIELD_HALF_Y, geo.FIELD_HALF_Y]


def _draw_blocks(ax: plt.Axes, sensory: dict, sel: np.ndarray, norm: Any) -> None:
    cmap = plt.get_cmap(SCAN_CMAP)
    rows = zip(sensory["t"][sel], sensory["block_lo"][sel], sensory["block_hi"][sel], strict=True)
    for t, a, b in rows:
        ax.add_patch(
            plt.Rectangle(tuple(a), *(b - a), fill=False, ec=cmap(norm(t)), lw=0.8, alpha=0.6)
        )


def _draw_ball_path(ax: plt.Axes, data: Data, norm: Any) -> None:
    state = data.get(STATE)
    if state is None:
        return
    sel = (state["t"] >= norm.vmin) & (state["t"] <= norm.vmax)
    xy = state["ball"][sel, :2]
    segments = np.stack([xy[:-1], xy[1:]], axis=1)
    path = LineCollection(segments, cmap=SCAN_CMAP, norm=norm, lw=3.0, zorder=2)
    path.set_array(state["t"][sel][:-1])
    ax.add_collection(path)


def _scan_legend(ax: plt.Axes, acuities: np.ndarray) -> None:
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color=plt.get_cmap(SCAN_CMAP)(0.6), lw=3))
    labels.append("true ball path (physics/state)")
    for h in acuities:
        handles.append(
            ax.scatter([], [], s=_marker_area(h), c="0.5", edgecolors="w", linewidths=0.6)
        )
        labels.append(f"fixation target, acuity h = {int(h)}")
    handles.append(plt.Rectangle((0, 0), 1, 1, fill=False, ec="0.8", lw=0.8))
    labels.append("block looked at")
    legend = ax.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncol=3,
        fontsize=8,
        facecolor="0.2",
        edgecolor="0.2",
        labelcolor="w",
    )
    legend.set_zorder(5)


def _snapshot_rows(data: Data, sensory: dict) -> np.ndarray:
    """SNAPSHOTS kept q(B) maps evenly spread over the fixations while the ball was in
    play (over all fixations without physics/state)."""
    rows = np.flatnonzero(sensory["qmap"] >= 0)
    state = data.get(STATE)
    if state is not None:
        playing = state["in_play"][truth_at(state, sensory["t"][rows])]
        rows = rows[playing] if playing.any() else rows
    pick = np.unique(np.linspace(0, len(rows) - 1, min(SNAPSHOTS, len(rows))).round().astype(int))
    return rows[pick]


def fig_q_ball(data: Data, path: Path) -> str:
    """Level 2's q(B) (sensory/belief q_ball), the posterior over which 8 x 8 px cell of
    the 16 x 32 grid holds the ball, at several times in play; the true ball's cell
    (shared.geometry.world_to_cell of physics/state's ball) outlined and the fixation's
    block dashed. Colour: probability, square-root scale."""
    sensory = data.need(SENSORY)
    state = data.get(STATE)
    rows = _snapshot_rows(data, sensory)
    if not len(rows):
        raise Skip("no q(B) map kept")
    ncols = min(4, len(rows))
    nrows = math.ceil(len(rows) / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(4.2 * ncols, 2.2 * nrows + 0.7), layout="constrained", squeeze=False
    )
    norm = PowerNorm(0.5, vmin=0.0, vmax=1.0)
    for ax, row in zip(axes.flat, rows, strict=False):
        image = _draw_qmap(ax, data, sensory, int(row), state, norm)
    for ax in axes.flat[len(rows) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("x (m)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)", fontsize=8)
    fig.colorbar(image, ax=axes, label="q(B = cell) (square-root scale)", shrink=0.9)
    fig.suptitle(
        "level 2 (sensory/belief): q(B) over the 16 x 32 grid; cyan box: the true "
        "ball's cell, white dashes: the block looked at"
    )
    _save(fig, path)
    return "" if state is not None else f"true cell not marked: {data.absent(STATE)}"


def _draw_qmap(ax: plt.Axes, data: Data, sensory: dict, row: int, state: dict | None, norm: Any):
    q = data.qmaps[sensory["qmap"][row]]
    image = ax.imshow(q, cmap="magma", norm=norm, extent=_world_extent(), origin="upper")
    lo, hi = sensory["block_lo"][row], sensory["block_hi"][row]
    ax.add_patch(plt.Rectangle(tuple(lo), *(hi - lo), fill=False, ec="w", lw=0.8, ls="--"))
    title = f"t = {sensory['t'][row]:.2f} s"
    if state is not None:
        bx, by = state["ball"][truth_at(state, sensory["t"][row : row + 1])[0], :2]
        r, c = (int(v) for v in geo.world_to_cell(bx, by, GRID_K))
        x_edges, y_edges = geo.grid_edges_world(GRID_K)
        ax.add_patch(
            plt.Rectangle(
                (x_edges[c], y_edges[r + 1]),
                x_edges[c + 1] - x_edges[c],
                y_edges[r] - y_edges[r + 1],
                fill=False,
                ec="c",
                lw=1.2,
            )
        )
        title += f", q(true cell) = {q[r, c]:.2f}"
    ax.set_title(title, fontsize=9)
    ax.set_xticks([-1.5, 0, 1.5])
    ax.set_yticks([-0.75, 0, 0.75])
    ax.tick_params(labelsize=7)
    return image


def fig_efe(data: Data, path: Path) -> str:
    """Expected free energy (nats). Level 2: the lowest G(L, h) over its 2560 saccades
    (risk + ambiguity, sensory/belief g_best[0]) and the spread of the next lowest. Level
    4: min_u G(u), then G(u) - min_u G and the policy posterior q(pi = u) = softmax(-gamma
    G + ln E) per target bin u over time, with the target y* it sends down."""
    sensory, intero = data.get(SENSORY), data.get(INTERO)
    why = {SENSORY: data.absent(SENSORY), INTERO: data.absent(INTERO)}
    if sensory is not None and not sensory["g_best"].shape[1]:
        sensory, why[SENSORY] = None, "sensory/belief carries no g_best"
    if sensory is None and intero is None:
        raise Skip(f"{why[SENSORY]}; {why[INTERO]}")
    n = (1 if sensory is not None else 0) + (3 if intero is not None else 0)
    fig, grid = plt.subplots(
        n, 1, figsize=(11, 2.3 * n + 0.6), sharex=True, layout="constrained", squeeze=False
    )
    axes = list(grid[:, 0])
    if sensory is not None:
        _draw_level2_efe(axes[0], data, sensory)
    if intero is not None:
        _draw_level4_efe(axes[-3:], data, intero)
        for ax in axes[:-2]:  # the line plots above the two images
            _blank_colorbar(fig, ax)
    axes[-1].set_xlabel("sim time t (s)")
    fig.suptitle("expected free energy and policy posterior")
    _save(fig, path)
    return "; ".join(why[k] for k, s in ((SENSORY, sensory), (INTERO, intero)) if s is None)


def _draw_level2_efe(ax: plt.Axes, data: Data, sensory: dict) -> None:
    g = sensory["g_best"]
    shade_out_of_play(ax, data)
    ax.fill_between(
        sensory["t"],
        np.fmin.reduce(g, axis=1),  # NaN pads (shorter g_best) ignored
        np.fmax.reduce(g, axis=1),
        color="C1",
        alpha=0.3,
        lw=0,
        label=f"the {g.shape[1]} lowest G",
    )
    ax.plot(sensory["t"], g[:, 0], color="C1", lw=0.8, label="lowest G (the saccade chosen)")
    ax.set_ylabel("G (nats)")
    ax.set_title("level 2: G(L, h) of the best saccades")
    ax.legend(loc="upper right", fontsize=8)
    _time_axes(ax, data)


def _bin_axis(data: Data, n: int) -> tuple[np.ndarray, str]:
    """Edges of the target bins on the y axis: their y_u (m) when the config's paddle bins
    match n, else the bin index."""
    from services.intero.model import Bins

    y = Bins.of(data.cfg.physics, data.cfg.intero).paddle_y
    if len(y) != n or n < 2:
        return np.arange(n + 1) - 0.5, "target bin u"
    mid = 0.5 * (y[1:] + y[:-1])
    return np.r_[2 * y[0] - mid[0], mid, 2 * y[-1] - mid[-1]], "target y_u (m)"


def _time_edges(t: np.ndarray) -> np.ndarray:
    if len(t) == 1:
        return np.array([t[0] - 0.1, t[0] + 0.1])
    mid = 0.5 * (t[1:] + t[:-1])
    return np.r_[2 * t[0] - mid[0], mid, 2 * t[-1] - mid[-1]]


def _draw_level4_efe(axes: Sequence[plt.Axes], data: Data, intero: dict) -> None:
    t, G, q = intero["t"], intero["G"], intero["q_pi"]
    g_min = G.min(axis=1)
    shade_out_of_play(axes[0], data)
    axes[0].plot(t, g_min, color="C4", lw=0.9)
    axes[0].set(ylabel="min_u G(u) (nats)", title="level 4: G of the best paddle-target policy")
    _time_axes(axes[0], data)
    u_edges, u_label = _bin_axis(data, G.shape[1])
    t_edges = _time_edges(t)
    rel = axes[1].pcolormesh(
        t_edges, u_edges, (G - g_min[:, None]).T, cmap="viridis_r", shading="flat"
    )
    plt.colorbar(rel, ax=axes[1], label="G(u) − min G (nats)")
    axes[1].set(ylabel=u_label, title="level 4: G(u) − min_u G(u) per target bin (0: the best)")
    post = axes[2].pcolormesh(
        t_edges, u_edges, q.T, cmap="Blues", vmin=0, vmax=max(q.max(), 1e-9), shading="flat"
    )
    plt.colorbar(post, ax=axes[2], label="q(π = u)")
    if u_label.startswith("target y"):
        axes[2].step(
            t, intero["y_star"], where="post", color="C3", lw=0.9, label="y* = Σ_u q(u) y_u"
        )
        axes[2].legend(loc="upper right", fontsize=8)
    axes[2].set(ylabel=u_label, title="level 4: policy posterior q(π = u)")
    for ax in axes[1:]:
        ax.set_xlim(*_time_limits(data))


def fig_free_energy(data: Data, path: Path) -> str:
    """Variational free energy F (nats) of each step: level 3's generalised filter
    (proprio/belief free_energy, symmetric-log scale: it spans orders of magnitude) and
    level 4's state inference (intero/belief free_energy)."""
    present = [(k, data.get(k)) for k in (PROPRIO, INTERO) if data.get(k) is not None]
    if not present:
        raise Skip(f"{data.absent(PROPRIO)}; {data.absent(INTERO)}")
    fig, axes = plt.subplots(
        len(present),
        1,
        figsize=(11, 2.8 * len(present) + 0.5),
        sharex=True,
        layout="constrained",
        squeeze=False,
    )
    names = {PROPRIO: "level 3 (proprio/belief)", INTERO: "level 4 (intero/belief)"}
    for i, (ax, (key, s)) in enumerate(zip(axes[:, 0], present, strict=True)):
        shade_out_of_play(ax, data, label=i == 0)
        colour = "C0" if key == PROPRIO else "C4"
        ax.plot(s["t"], s["free_energy"], color=colour, lw=0.6, alpha=0.6, label="F per step")
        ax.plot(
            s["t"],
            running_median(s["t"], s["free_energy"]),
            color="k",
            lw=1.0,
            label=f"running median over {MEDIAN_S:g} s",
        )
        if key == PROPRIO:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.set(ylabel="F (nats)", title=f"{names[key]}: free energy F")
        _time_axes(ax, data)
        ax.legend(loc="lower right", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("sim time t (s)")
    _save(fig, path)
    return "; ".join(data.absent(k) for k in (PROPRIO, INTERO) if data.get(k) is None)


MEDIAN_S = 0.5  # s: the free energy's running median window


def running_median(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The median of values over a window of MEDIAN_S sim seconds (in samples: MEDIAN_S
    over the median step), centred, edges held."""
    from scipy.ndimage import median_filter

    step = float(np.median(np.diff(t))) if len(t) > 1 else MEDIAN_S
    size = max(1, round(MEDIAN_S / max(step, 1e-9)))
    return median_filter(values, size=size, mode="nearest")


def fig_paddle_target(data: Data, path: Path) -> str:
    """The paddle target y* (m) of level 3 (the target in force) and of level 4 (sum_u q(u)
    y_u, +- its sd) against y_c, where the ball's centre crossed the paddle line x =
    player_x + paddle half thickness + ball radius (from physics/state), with the paddle's
    true y; below, each level's y* in force match.TARGET_LEAD_S before each crossing minus y_c,
    against the band the paddle covers."""
    data.need(STATE)
    proprio, intero = data.get(PROPRIO), data.get(INTERO)
    if proprio is None and intero is None:
        raise Skip(f"{data.absent(PROPRIO)}; {data.absent(INTERO)}")
    c = crossings(data)
    fig, (top, low) = plt.subplots(
        2, 1, figsize=(11, 7), sharex=True, height_ratios=(2, 1), layout="constrained"
    )
    _draw_targets(top, data, proprio, intero, c)
    _draw_target_errors(low, data, proprio, intero, c)
    _save(fig, path)
    notes = [data.absent(k) for k, s in ((PROPRIO, proprio), (INTERO, intero)) if s is None]
    if not len(c.t):
        notes.append("the ball never reached the paddle line in the recording")
    notes.append(_span_note(data, detail_span(data)))
    return "; ".join(n for n in notes if n)


def _draw_targets(
    ax: plt.Axes, data: Data, proprio: dict | None, intero: dict | None, c: Crossings
) -> None:
    state = data.need(STATE)
    shade_out_of_play(ax, data, label=True)
    ax.plot(state["t"], state["ball"][:, 1], color="0.6", lw=0.6, label="true ball y")
    ax.plot(state["t"], state["player"][:, 1], color="k", lw=1.0, label="true paddle y")
    if proprio is not None:
        ax.plot(proprio["t"], proprio["y_star"], color="C0", lw=1.0, label="level 3 y* (in force)")
    if intero is not None:
        t, y, sd = intero["t"], intero["y_star"], np.sqrt(intero["y_star_var"])
        ax.fill_between(t, y - sd, y + sd, step="post", color="C1", alpha=0.12, lw=0)
        ax.step(t, y, where="post", color="C1", lw=1.0, label="level 4 y* ± sd")
    ax.plot(c.t[c.returned], c.y[c.returned], "o", color="C2", ms=7, label="crossing y_c: returned")
    ax.plot(c.t[~c.returned], c.y[~c.returned], "X", color="C3", ms=8, label="crossing y_c: missed")
    ax.set(ylabel="y (m)", ylim=(-1.05 * geo.FIELD_HALF_Y, 1.05 * geo.FIELD_HALF_Y))
    ax.set_title(
        f"paddle target y* against where the ball crossed the paddle line x = {data.line_x():.3f} m"
        + _span_suffix(data, detail_span(data))
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _time_axes(ax, data, detail_span(data))


def _draw_target_errors(
    ax: plt.Axes, data: Data, proprio: dict | None, intero: dict | None, c: Crossings
) -> None:
    from shared import world

    reach = world.PADDLE_HALF_LENGTH + world.BALL_RADIUS
    ax.axhspan(
        -reach,
        reach,
        color="C2",
        alpha=0.12,
        lw=0,
        label=f"|error| < paddle half length + ball radius ({reach:.3f} m)",
    )
    from aifpong.match import TARGET_LEAD_S

    for key, s, colour, shift in ((PROPRIO, proprio, "C0", -0.04), (INTERO, intero, "C1", 0.04)):
        if s is None or not len(c.t):
            continue
        # The target in force TARGET_LEAD_S before each crossing (sim --json's measure).
        err = s["y_star"][truth_at(s, c.t - TARGET_LEAD_S)] - c.y
        level = "level 3" if key == PROPRIO else "level 4"
        ax.vlines(c.t + shift, 0, err, color=colour, lw=1.5)
        ax.plot(
            c.t + shift,
            err,
            "o",
            color=colour,
            ms=4,
            label=f"{level}: y*(t_c - {TARGET_LEAD_S:g} s) - y_c",
        )
    ax.axhline(0, color="k", lw=0.6)
    ax.set(xlabel="sim time t (s)", ylabel=f"y*(t_c − {TARGET_LEAD_S:g} s) − y_c (m)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _time_axes(ax, data, detail_span(data))


EVENT_ROWS = (  # (kind, side, label, marker, colour), top to bottom
    ("serve", None, "serve", "|", "0.4"),
    ("hit", "player", "player hit", "o", "C2"),
    ("hit", "opponent", "opponent hit", "o", "C0"),
    ("wall", None, "wall bounce", ".", "0.6"),
    ("point", "player", "point to player (opponent missed)", "*", "C2"),
    ("point", "opponent", "point to opponent (player missed)", "X", "C3"),
    ("timeout", None, "timeout (re-served)", "s", "C1"),
)


def fig_events(data: Data, path: Path) -> str:
    """The game's events (physics/event) as a timeline, one row per kind and side, and
    below the running counts of player hits and misses (points won by the opponent)."""
    data.need(EVENT)
    fig, (top, low) = plt.subplots(
        2, 1, figsize=(11, 5.5), sharex=True, height_ratios=(3, 2), layout="constrained"
    )
    shade_out_of_play(top, data)
    for row, (kind, side, _label, marker, colour) in enumerate(EVENT_ROWS):
        t = [e.t for e in data.events if e.kind == kind and (side is None or e.side == side)]
        top.plot(
            t,
            np.full(len(t), -row),
            marker,
            color=colour,
            ms=6 if marker == "." else 9,
            mew=2 if marker == "|" else 1,
        )
    top.set_yticks(-np.arange(len(EVENT_ROWS)), [r[2] for r in EVENT_ROWS], fontsize=8)
    top.set_ylim(-len(EVENT_ROWS) + 0.5, 0.5)
    top.set_title("hit / miss timeline (physics/event)")
    _time_axes(top, data)
    _draw_running_counts(low, data)
    _save(fig, path)
    return ""


def _draw_running_counts(ax: plt.Axes, data: Data) -> None:
    t0, t1 = data.t_range
    for kind, side, label, colour in (
        ("hit", "player", "player hits", "C2"),
        ("point", "opponent", "player misses", "C3"),
    ):
        t = [e.t for e in data.events if e.kind == kind and e.side == side]
        ax.step(
            [t0, *t, t1],
            [0, *range(1, len(t) + 1), len(t)],
            where="post",
            color=colour,
            label=label,
        )
    ax.set(xlabel="sim time t (s)", ylabel="count")
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.legend(loc="upper left", fontsize=8)
    _time_axes(ax, data)


def fig_learning_curve(data: Data, path: Path) -> str:
    """The learning curve of `aifpong sim --plot-learning` (the same drawing): the player's
    hits in each finished rally (serve to point or timeout, from physics/event), their
    moving mean, the first and last windows' means; drawn when level 4 (intero/belief),
    the level that learns, is in the recording."""
    data.need(INTERO)
    data.need(EVENT)
    from aifpong.match import RallyTap
    from aifpong.sim import plot_learning

    rallies = RallyTap()
    for event in data.events:
        rallies(EVENT, event)
    if not rallies.hits:
        raise Skip("no rally finished in the recording (no point or timeout event)")
    first, last = rallies.window_means()
    run = data.run
    seen = [k.split("/")[0] for k in (SENSORY, PROPRIO, INTERO) if data.get(k) is not None]
    result = {
        "agent": run.get("agent", "aif"),
        "levels": run["levels"].split(",") if run.get("levels") else seen,
        "evidence": run.get("evidence"),
        "naive": data.cfg.intero.naive if "config" in run else False,
        "seed": run.get("seed", "not recorded"),
        "hits_per_rally": rallies.hits,
        "hits_per_rally_first50": first,
        "hits_per_rally_last50": last,
    }
    plot_learning(result, path)
    return f"{len(rallies.hits)} rallies"


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One figure of the report: file stem, title, caption (HTML), how to draw it."""

    name: str
    title: str
    caption: str
    draw: Callable[[Data, Path], str]


FIGURES = (
    FigureSpec(
        "ball_belief",
        "Level 3: the ball's believed position against the truth",
        "proprio/belief <code>mean[0]</code>, <code>mean[1]</code> (bx, by, m) with the band "
        "μ ± 2σ, σ = √cov<sub>ii</sub>, against physics/state <code>ball</code> (dashed). "
        "Bottom: |μ − b| (cm, log scale) at the sim times where both exist, and the 2σ "
        "radius 2√(σ<sub>x</sub>² + σ<sub>y</sub>²). Grey: ball not in play.",
        fig_ball_belief,
    ),
    FigureSpec(
        "scan_path",
        "Level 2: the scan path over a camera frame",
        f"{SCAN_WINDOW_S:g} s of sensory/belief fixations around the first player hit: each "
        "fixation's eye target (normalised coordinates, drawn in world metres via "
        "shared.geometry) coloured by sim time (s), marker area growing with the acuity h "
        "(1 fine … 5 coarse), the block it looked at outlined; white: the believed eye path; "
        "red dashes: the true ball path (physics/state); background: the camera/frame image "
        "nearest the window's centre.",
        fig_scan_path,
    ),
    FigureSpec(
        "q_ball",
        "Level 2: q(B) snapshots",
        "sensory/belief <code>q_ball</code>: the posterior q(B) over the 16 × 32 grid (cells "
        "of 8 × 8 px, 11.7 cm) at evenly spread times while the ball is in play "
        "(probability, square-root colour scale, axes in m). Cyan box: the cell holding the "
        "true ball (physics/state); white dashes: the block the fixation looked at.",
        fig_q_ball,
    ),
    FigureSpec(
        "efe",
        "Expected free energy and policy posterior (levels 2 and 4)",
        "Level 2: G(L, h) = risk + ambiguity (nats) of the best saccades, sensory/belief "
        "<code>g_best</code> (lowest first; the message carries no policy posterior). Level 4 "
        "(intero/belief): min<sub>u</sub> G(u) (nats); G(u) − min G per target bin u over time; "
        "the policy posterior q(π = u) = σ(ln E − γG) and y* = Σ<sub>u</sub> q(u) "
        "y<sub>u</sub> (m).",
        fig_efe,
    ),
    FigureSpec(
        "free_energy",
        "Free energy of levels 3 and 4",
        "Variational free energy F (nats) per step: proprio/belief <code>free_energy</code> "
        "(the generalised filter; symmetric-log scale, linear within ±1) and intero/belief "
        "<code>free_energy</code> (the discrete state inference).",
        fig_free_energy,
    ),
    FigureSpec(
        "paddle_target",
        "The paddle target y* against the ball's crossing point",
        "proprio/belief <code>y_star</code> (level 3's target in force) and intero/belief "
        "<code>y_star</code> ± √<code>y_star_var</code> (m), with the true paddle and ball y; "
        "markers: y<sub>c</sub>, where the ball's centre crossed the paddle line x = "
        "player_x + paddle half thickness + ball radius (interpolated between physics/state "
        "samples), green if the player hit it within 0.15 s, red if not. Bottom: "
        "y*(t<sub>c</sub>) − y<sub>c</sub> (m), the shaded band being the reach of the paddle.",
        fig_paddle_target,
    ),
    FigureSpec(
        "events",
        "Hit / miss timeline",
        "physics/event by kind and side over sim time (s); below, the running counts of the "
        "player's hits and misses (points won by the opponent).",
        fig_events,
    ),
    FigureSpec(
        "learning_curve",
        "Learning curve (level 4)",
        "The player's hits per finished rally (serve to point or timeout, from physics/event) "
        "over the rallies, their moving mean and the first and last windows' means: the "
        "figure of <code>aifpong sim --plot-learning</code>. Drawn when intero/belief (level "
        "4, which learns) is recorded.",
        fig_learning_curve,
    ),
)


# --- the report ------------------------------------------------------------------------------


def _quiet(_: str) -> None:
    pass


def gather(
    messages: Iterable[tuple[str, float, Message]],
    keys: Iterable[str] | None = None,
    progress: Progress = _quiet,
) -> Gatherer:
    """Every (key, log time, message) into a Gatherer; a progress line now and then."""
    gatherer = Gatherer(keys)
    n = 0
    for n, (key, _log_t, msg) in enumerate(messages, start=1):
        gatherer.add(key, msg)
        if n % PROGRESS_EVERY == 0:
            progress(f"read {n} messages (sim time {gatherer.t_range[1]:.1f} s)")
    progress(f"read {n} messages")
    return gatherer


def build_report(
    messages: Iterable[tuple[str, float, Message]],
    out_dir: Path,
    progress: Progress = _quiet,
    keys: Iterable[str] | None = None,
    cfg: Config | None = None,
    run: Mapping[str, str] | None = None,
    source: str | Callable[[], str] = "",
) -> dict[str, Any]:
    """Draw every figure the messages allow into out_dir, and out_dir/index.html.

    ``messages``: (key relative to the prefix, log time s, message); only the report's
    TOPICS (restricted to ``keys`` when given) are kept. ``cfg`` gives the paddle line and
    level 4's bins (default: the default config); ``run`` what is known of the run (a
    recording's metadata: agent, seed, levels, evidence), shown in the index and the
    learning curve's title; ``source`` a line on where the messages came from (or a
    function giving it once they have all been read). Returns the index's path, the
    figures written {name: {file, title, caption, note}}, the figures skipped {name: why},
    the message counts per topic and the summary numbers.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = gather(messages, keys, progress).finish(cfg or load_config(), dict(run or {}))
    written: dict[str, dict[str, str]] = {}
    skipped: dict[str, str] = {}
    for i, spec in enumerate(FIGURES, start=1):
        progress(f"figure {i}/{len(FIGURES)}: {spec.name}")
        path = out_dir / f"{spec.name}.png"
        try:
            note = spec.draw(data, path)
        except Skip as why:
            plt.close("all")
            skipped[spec.name] = str(why)
            continue
        written[spec.name] = {
            "file": path.name,
            "title": spec.title,
            "caption": spec.caption,
            "note": note,
        }
    numbers = summary(data)
    note = source() if callable(source) else source
    index = write_index(out_dir, written, skipped, numbers, data, note)
    return {
        "out": str(out_dir),
        "index": str(index),
        "figures": written,
        "skipped": skipped,
        "messages": data.counts,
        "ignored_messages": data.ignored,
        "summary": numbers,
    }


# --- index.html ------------------------------------------------------------------------------


SUMMARY_ROWS = (  # (key, label, format)
    ("duration_s", "duration (sim time)", "{:.2f} s"),
    ("serves", "serves", "{}"),
    ("hits", "player hits", "{}"),
    ("misses", "player misses (points to the opponent)", "{}"),
    ("hit_rate", "hit rate = hits / (hits + misses)", "{:.1%}"),
    ("opponent_hits", "opponent hits", "{}"),
    ("opponent_misses", "opponent misses (points to the player)", "{}"),
    ("timeouts", "timeouts", "{}"),
    ("ball_rmse_m", "ball RMSE, level 3 belief vs truth", "{:.4f} m"),
    ("ball_rmse_in_play_m", "ball RMSE while in play", "{:.4f} m"),
    ("gaze_on_ball_rate", "gaze on ball (fixation block holds the ball)", "{:.1%}"),
    ("crossings", "crossings of the paddle line", "{}"),
    ("y_star_error_m", "mean |y* − y_c| at the crossings, level 3", "{:.3f} m"),
    ("intero_y_star_error_m", "mean |y* − y_c| at the crossings, level 4", "{:.3f} m"),
    ("target_error_m_p50", "|y* − y_c| 0.3 s before, level 3, p50", "{:.3f} m"),
    ("target_error_m_p90", "|y* − y_c| 0.3 s before, level 3, p90", "{:.3f} m"),
    ("l4_target_error_m_p50", "|y* − y_c| 0.3 s before, level 4, p50", "{:.3f} m"),
    ("l4_target_error_m_p90", "|y* − y_c| 0.3 s before, level 4, p90", "{:.3f} m"),
)


def _summary_table(numbers: dict[str, Any]) -> str:
    rows = []
    for key, label, fmt in SUMMARY_ROWS:
        value = numbers.get(key)
        shown = "–" if value is None else fmt.format(value)
        rows.append(f"<tr><th>{html.escape(label)}</th><td>{html.escape(shown)}</td></tr>")
    score = numbers.get("score")
    if score:
        rows.append(
            f"<tr><th>final score (player : opponent)</th>"
            f"<td>{score['player']} : {score['opponent']}</td></tr>"
        )
    return "<table>\n" + "\n".join(rows) + "\n</table>"


def _figure_html(name: str, fig: dict[str, str]) -> str:
    note = f" <em>({html.escape(fig['note'])})</em>" if fig["note"] else ""
    return (
        f'<figure id="{name}">\n<h2>{html.escape(fig["title"])}</h2>\n'
        f'<a href="{fig["file"]}"><img src="{fig["file"]}" alt="{html.escape(fig["title"])}"></a>\n'
        f"<figcaption>{fig['caption']}{note}</figcaption>\n</figure>"
    )


RUN_KEYS = ("source", "agent", "levels", "evidence", "seed", "serves")  # shown in the index


def write_index(
    out_dir: Path, written: dict, skipped: dict, numbers: dict, data: Data, source: str = ""
) -> Path:
    """index.html: where the data came from, the summary table, what was not drawn and
    why, then every figure with its caption."""
    titles = {spec.name: spec.title for spec in FIGURES}
    missing = "".join(
        f"<li><b>{html.escape(titles[name])}</b> ({name}.png): {html.escape(why)}</li>\n"
        for name, why in skipped.items()
    )
    counts = ", ".join(f"{k}: {n}" for k, n in data.counts.items())
    run = ", ".join(f"{k} {v}" for k, v in data.run.items() if k in RUN_KEYS and v)
    contents = "".join(
        f'<li><a href="#{name}">{html.escape(fig["title"])}</a></li>\n'
        for name, fig in written.items()
    )
    body = [
        "<h1>aif-pong match report</h1>",
        f"<p>{html.escape(source)}</p>" if source else "",
        f"<p>Run: {html.escape(run)}.</p>" if run else "",
        f"<p>Messages read per topic: {html.escape(counts)}. Time axis: each message's sim "
        "time t (s).</p>",
        _summary_table(numbers),
        f"<h2>Not drawn</h2>\n<ul>\n{missing}</ul>" if skipped else "",
        f"<h2>Figures</h2>\n<ol>\n{contents}</ol>" if written else "",
        *(_figure_html(name, fig) for name, fig in written.items()),
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        "<title>aif-pong match report</title>\n<style>\n"
        "body { font-family: sans-serif; max-width: 1400px; margin: 1em auto; }\n"
        "img { max-width: 100%; } figure { margin: 2em 0; }\n"
        "table { border-collapse: collapse; } th, td { padding: 2px 10px; text-align: left; "
        "border-bottom: 1px solid #ddd; }\n</style>\n</head>\n<body>\n"
        + "\n".join(part for part in body if part)
        + "\n</body>\n</html>\n"
    )
    path = out_dir / "index.html"
    path.write_text(page, encoding="utf-8")
    return path


# --- command line ----------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `aifpong report`."""
    parser.add_argument("input", metavar="IN.mcap", help="a recording (aifpong sim --record)")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder for the figures")
    parser.add_argument(
        "--keys",
        nargs="+",
        action="extend",
        metavar="KEYEXPR",
        default=None,
        help="read only the report topics these key expressions match (after IN.mcap; the "
        f"topics: {', '.join(TOPICS)}; default: all of them)",
    )


def selected_topics(keys: Sequence[str] | None) -> list[str] | None:
    """The report topics that the key expressions ``keys`` match (None: all); refused
    (ReportInputError) when an expression is invalid or they match none."""
    if keys is None:
        return None
    from aifpong.recording.files import RecordingError, key_filter

    try:
        wanted = key_filter(list(keys))
    except RecordingError as exc:
        raise ReportInputError(f"--keys: {exc}") from None
    topics = [topic for topic in TOPICS if wanted(topic)]
    if not topics:
        raise ReportInputError(
            f"--keys {' '.join(keys)} matches none of the report's topics: {', '.join(TOPICS)}"
        )
    return topics


def check_out(path: Path) -> None:
    """Refuse an --out that is a file, or a folder that cannot be made or written."""
    if path.exists() and not path.is_dir():
        raise ReportInputError(f"--out {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportInputError(f"--out {path}: cannot make the folder: {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ReportInputError(f"--out {path}: the folder is not writable")


def recorded_config(meta: Mapping[str, str], fallback: Config) -> Config:
    """The physics and intero sections the recording ran under (`sim --record` stores its
    whole config as JSON), laid over the defaults as --set overrides; fallback when the
    recording holds none or it does not validate here."""
    from shared.config import ConfigError

    text = meta.get("config")
    if not text:
        return fallback
    try:
        raw = json.loads(text)
        overrides = [
            f"{section}.{key}={json.dumps(value)}"
            for section in ("physics", "intero")
            for key, value in raw.get(section, {}).items()
        ]
        return load_config(overrides=overrides)
    except (ValueError, TypeError, AttributeError, ConfigError):
        return fallback


def open_recording(path: Path, topics: Sequence[str] | None) -> tuple[Iterator, dict, Any]:
    """(messages, the recording's aifpong metadata, its ReadStats) of a checked recording;
    ReportInputError for a missing or non-MCAP file."""
    from aifpong.recording.files import (
        METADATA_NAME,
        ReadStats,
        RecordingError,
        read_messages,
        read_metadata,
    )

    try:
        meta = read_metadata(path).get(METADATA_NAME, {})
        stats = ReadStats()
        messages = read_messages(path, keys=list(topics or TOPICS), stats=stats)
    except RecordingError as exc:
        raise ReportInputError(str(exc)) from None
    return messages, meta, stats


def _source_line(path: Path, stats: Any) -> str:
    state = "complete" if stats.complete else f"cut short ({stats.unreadable_bytes} bytes unread)"
    bad = f", {stats.undecodable} undecodable payloads skipped" if stats.undecodable else ""
    return f"Recording {path.name}: {state}{bad}."


def run(args: argparse.Namespace) -> int:
    """`aifpong report IN.mcap --out DIR`: build the report; JSON summary on stdout; 2 on a
    missing or non-MCAP input, an unusable --out or --keys that select nothing."""

    def progress(line: str) -> None:
        print(f"aifpong report: {line}", file=sys.stderr, flush=True)

    cfg = getattr(args, "cfg", None)
    cfg = cfg if isinstance(cfg, Config) else load_config()
    source, out = Path(args.input), Path(args.out)
    try:
        topics = selected_topics(args.keys)
        messages, meta, stats = open_recording(source, topics)
        check_out(out)
        progress(f"reading {source}")
        result = build_report(
            messages,
            out,
            progress,
            keys=topics,
            cfg=recorded_config(meta, cfg),
            run=meta,
            source=lambda: _source_line(source, stats),  # known once it has been read
        )
    except ReportInputError as exc:
        print(f"aifpong report: {exc}", file=sys.stderr)
        return 2
    result["recording"] = {
        "path": str(source),
        "complete": stats.complete,
        "unreadable_bytes": stats.unreadable_bytes,
        "undecodable": stats.undecodable,
    }
    if not sum(result["messages"].values()):
        progress(f"warning: {source} holds no message of the report's topics")
    progress(
        f"{len(result['figures'])} figures written, {len(result['skipped'])} skipped: "
        f"{result['index']}"
    )
    print(json.dumps(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m aifpong.recording.report ...`: the same as `aifpong report ...`."""
    parser = argparse.ArgumentParser(prog="aifpong report", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
