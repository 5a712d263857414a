"""The live view's pure part: decoded messages in, the JSON snapshots the page draws out.

Nothing here does I/O. A :class:`Timeline` keeps what the page needs of each message (a
*digest*: small, JSON-ready, already in the frame the page draws in) in sim-time order, so
one structure serves both a running match (bounded to the plots' window) and a whole
recording (looked up at any sim time for play and seek). :func:`snapshot` assembles one
page update from a timeline at a sim time, with the services' state and the game figures
in the shape ``aifpong monitor`` gathers them (:func:`services_view`).

Coordinates stay owned by shared/geometry.py: everything drawn over the camera frame goes
out in image pixels (continuous row, col), everything on the table in world metres with
the field's and paddles' sizes alongside (:func:`world_layout`), so the page converts
nothing it could get wrong.
"""

from __future__ import annotations

import bisect
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from aifpong.monitor import STALE_PERIODS, GameTally, game_from_stats
from aifpong.recording import video
from aifpong.recording.video import HEAT_ALPHA, HEAT_DECADES, HEAT_HIGH, HEAT_LOW, heat_weights
from services.baseline.core import crossing_y, player_line_x
from shared import geometry as geo
from shared import world
from shared.messages import (
    Frame,
    InteroBelief,
    Message,
    PhysicsEvent,
    PhysicsState,
    ProprioBelief,
    SensoryBelief,
    Stats,
)

STATE_KEY = "physics/state"
EVENT_KEY = "physics/event"
FRAME_KEY = "camera/frame"
SENSORY_KEY = "sensory/belief"
PROPRIO_KEY = "proprio/belief"
INTERO_KEY = "intero/belief"
STATS_KEYS = "*/stats"
# What the view reads of the bus or of a recording, and the schema each key carries.
SCHEMAS: dict[str, type[Message]] = {
    STATE_KEY: PhysicsState,
    EVENT_KEY: PhysicsEvent,
    FRAME_KEY: Frame,
    SENSORY_KEY: SensoryBelief,
    PROPRIO_KEY: ProprioBelief,
    INTERO_KEY: InteroBelief,
    STATS_KEYS: Stats,
}

PLOT_WINDOW_S = 30.0  # the plots show the last this many seconds of sim time
PLOT_STEP_S = 0.1  # and a point at most this often: 300 per series, whatever the topic rate
STATS_PERIOD_S = 1.0  # <service>/stats period, for calling a recorded service silent
DIGITS = 4  # decimals sent: 0.1 mm, far below a pixel


def _r(value: float) -> float:
    return round(float(value), DIGITS)


def _rs(values: Iterable[float]) -> list[float]:
    return [_r(v) for v in values]


# --- geometry of what is drawn -----------------------------------------------------------


def ellipse_2sigma(cov: np.ndarray) -> dict[str, float]:
    """The 2-sigma ellipse of a 2x2 covariance over world (x, y): semi-axes rx >= ry (m)
    and the angle of rx's axis from +x (rad, counter-clockwise), from its eigenvectors."""
    sym = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
    values, vectors = np.linalg.eigh(sym)  # ascending
    major = vectors[:, 1]
    return {
        "rx": _r(2.0 * math.sqrt(max(values[1], 0.0))),
        "ry": _r(2.0 * math.sqrt(max(values[0], 0.0))),
        "angle": _r(math.atan2(major[1], major[0])),
    }


def pixel_of_world(x: float, y: float) -> list[float]:
    """Continuous image pixel [row, col] of world point (x, y)."""
    row, col = geo.world_to_pixel(x, y)
    return [_r(row), _r(col)]


def pixel_of_eye(eye: np.ndarray) -> list[float]:
    """Continuous image pixel [row, col] of a normalised eye position."""
    return pixel_of_world(*geo.norm_to_world(float(eye[0]), float(eye[1])))


def block_pixels(lo: np.ndarray, hi: np.ndarray) -> list[float]:
    """The pixel box [row0, col0, row1, col1] (row0 < row1) of the world block with corners
    lo (min x, min y) and hi (max x, max y): rows grow as y falls."""
    r0, c0 = pixel_of_world(lo[0], hi[1])
    r1, c1 = pixel_of_world(hi[0], lo[1])
    return [r0, c0, r1, c1]


def heat_levels(q: np.ndarray) -> list[int]:
    """q(B) per grid cell (row-major) as 0..255: the video's log scale, 10^-HEAT_DECADES
    and below 0, 1 at 255."""
    return [int(v) for v in np.rint(heat_weights(q) * 255.0).astype(int).ravel()]


def world_layout() -> dict[str, Any]:
    """The sizes the page draws the table with (m), the image's size (px) and the heat
    map's colours (RGB, the video's), sent with every snapshot."""
    return {
        "half_x": geo.FIELD_HALF_X,
        "half_y": geo.FIELD_HALF_Y,
        "ball_radius": world.BALL_RADIUS,
        "paddle_half_length": world.PADDLE_HALF_LENGTH,
        "paddle_half_thickness": world.PADDLE_HALF_THICKNESS,
        "image": [geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH],
        "heat_low": [int(v) for v in HEAT_LOW],
        "heat_high": [int(v) for v in HEAT_HIGH],
        "heat_alpha": HEAT_ALPHA,
        "heat_decades": HEAT_DECADES,
    }


def true_crossing(state: PhysicsState) -> float | None:
    """Where the true ball will cross the player's paddle line (m, walls folded) while it
    is in play and heading there; None otherwise (it has no crossing to aim at)."""
    if not state.in_play:
        return None
    bx, by, bvx, bvy = (float(v) for v in state.ball)
    return crossing_y(bx, by, bvx, bvy, player_line_x(float(state.player[0])))


# --- digests: what the page needs of each message -----------------------------------------


def digest_state(msg: PhysicsState) -> dict[str, Any]:
    crossing = true_crossing(msg)
    return {
        "t": _r(msg.t),
        "ball": _rs(msg.ball),
        "player": _rs(msg.player),
        "opponent": _rs(msg.opponent),
        "score": {"player": int(msg.score_player), "opponent": int(msg.score_opponent)},
        "serve": int(msg.serve),
        "in_play": bool(msg.in_play),
        "crossing_y": None if crossing is None else _r(crossing),
    }


def digest_frame(msg: Frame, frame_id: int) -> dict[str, Any]:
    return {
        "id": frame_id,
        "t": _r(msg.t),
        "gaze": pixel_of_eye(msg.eye),
        "acuity": int(msg.acuity),
    }


def digest_sensory(msg: SensoryBelief) -> dict[str, Any]:
    rows, cols = msg.q_ball.shape
    return {
        "t": _r(msg.t),
        "grid": [int(rows), int(cols)],
        "heat": heat_levels(msg.q_ball),
        "q_max": _r(msg.q_ball.max()),
        "block": block_pixels(msg.block_lo, msg.block_hi),
        "eye": pixel_of_eye(msg.eye),
        "acuity": int(msg.acuity),
        "p_ball": _r(msg.what[1]),
        "ratio": _r(min(msg.block_ratio, 1e6)),
    }


def digest_proprio(msg: ProprioBelief) -> dict[str, Any]:
    py, oy = ProprioBelief.PADDLE_Y, ProprioBelief.OPPONENT_Y
    crossing = None
    if msg.crossing_known:
        crossing = {"y": _r(msg.crossing_y), "sd": _r(math.sqrt(msg.crossing_var))}
    return {
        "t": _r(msg.t),
        "ball": _rs(msg.mean[:4]),
        "ellipse": ellipse_2sigma(msg.cov[:2, :2]),
        "paddle_y": _r(msg.mean[py]),
        "opponent_y": _r(msg.mean[oy]),
        "y_star": _r(msg.y_star),
        "source": msg.target_source,
        "free_energy": _r(msg.free_energy),
        "ball_seen": bool(msg.ball_seen),
        "crossing": crossing,
    }


def digest_intero(msg: InteroBelief) -> dict[str, Any]:
    return {
        "t": _r(msg.t),
        "y_star": _r(msg.y_star),
        "y_star_sd": _r(math.sqrt(msg.y_star_var)),
        "free_energy": _r(msg.free_energy),
        "outcome": msg.outcome,
    }


def digest_stats(msg: Stats) -> dict[str, Any]:
    """A service's stats as the services panel shows them (see :func:`services_view`)."""
    return {"t": msg.t, "rate_hz": msg.rate_hz, "topics": msg.topics, "extra": msg.extra}


# --- tracks and the timeline ----------------------------------------------------------------


class Track(video.Track):
    """Values in sim-time order, looked up by bisection (video's), with ranges and trimming
    for the live window."""

    def index_at(self, t: float) -> int | None:
        i = bisect.bisect_right(self.times, t)
        return i - 1 if i else None

    def between(self, t0: float, t1: float) -> list[tuple[float, Any]]:
        """(t, value) stamped in [t0, t1]."""
        i, j = bisect.bisect_left(self.times, t0), bisect.bisect_right(self.times, t1)
        return list(zip(self.times[i:j], self.values[i:j], strict=True))

    def drop_before(self, t: float) -> int:
        """Forget what is stamped before t, keeping the newest of it (the value in force
        at t); returns how many were dropped."""
        i = max(bisect.bisect_left(self.times, t) - 1, 0)
        del self.times[:i], self.values[:i]
        return i

    def __len__(self) -> int:
        return len(self.times)


# What a snapshot holds of the timeline at its time (see Timeline.at).
DRAWN = ("state", "frame", "frame_sensory", "sensory", "proprio", "intero")
# The plotted series: level 3's and level 4's free energy, and both levels' target error.
SERIES = ("f3", "f4", "err3", "err4")


class Timeline:
    """The digests of a match in sim-time order, and the plotted series.

    ``keep_s`` bounds a live timeline to the newest seconds of sim time (None: keep all,
    as for a recording). Frames keep their images beside their digests, under the frame's
    id (its arrival number), only the newest when bounded.
    """

    def __init__(self, keep_s: float | None = None) -> None:
        self.keep_s = keep_s
        self.state, self.frame, self.sensory = Track(), Track(), Track()
        self.proprio, self.intero, self.events = Track(), Track(), Track()
        self.stats: dict[str, Track] = {}
        self.series: dict[str, Track] = {name: Track() for name in SERIES}
        self.images: dict[int, np.ndarray] = {}
        self.frames_seen = 0
        self.tally = GameTally()
        self.newest_t: float | None = None
        self.oldest_t: float | None = None  # of the drawn topics (stats aside)

    def add(self, key: str, msg: Message) -> bool:
        """Take what the page needs of one decoded message; False when the key or its
        schema is none the view draws."""
        t = float(msg.t)
        if key == STATE_KEY and isinstance(msg, PhysicsState):
            self.state.add(t, digest_state(msg))
        elif key == FRAME_KEY and isinstance(msg, Frame):
            self.frames_seen += 1
            self.frame.add(t, digest_frame(msg, self.frames_seen))
            self.images[self.frames_seen] = msg.image
        elif key == SENSORY_KEY and isinstance(msg, SensoryBelief):
            self.sensory.add(t, digest_sensory(msg))
        elif key == PROPRIO_KEY and isinstance(msg, ProprioBelief):
            digest = digest_proprio(msg)
            self.proprio.add(t, digest)
            self._plot("f3", t, digest["free_energy"])
            self._plot("err3", t, self._target_error(t, digest["y_star"]))
        elif key == INTERO_KEY and isinstance(msg, InteroBelief):
            digest = digest_intero(msg)
            self.intero.add(t, digest)
            self._plot("f4", t, digest["free_energy"])
            self._plot("err4", t, self._target_error(t, digest["y_star"]))
        elif key == EVENT_KEY and isinstance(msg, PhysicsEvent):
            self.tally.add(msg)
            self.events.add(t, self.tally.figures())
            return True
        elif key.endswith("/stats") and isinstance(msg, Stats):
            self.stats.setdefault(msg.service, Track()).add(t, digest_stats(msg))
            return True
        else:
            return False
        self._note_time(t)
        return True

    def _note_time(self, t: float) -> None:
        self.newest_t = t if self.newest_t is None else max(self.newest_t, t)
        self.oldest_t = t if self.oldest_t is None else min(self.oldest_t, t)
        if self.keep_s is not None:
            self._trim(self.newest_t - self.keep_s)

    def _trim(self, before: float) -> None:
        for track in (self.state, self.sensory, self.proprio, self.intero, self.events):
            track.drop_before(before)
        for track in (*self.series.values(), *self.stats.values()):
            track.drop_before(before)
        self.frame.drop_before(self.newest_t or before)  # the newest frame is all a live page needs
        kept = set(d["id"] for d in self.frame.values)
        for frame_id in [i for i in self.images if i not in kept]:
            del self.images[frame_id]
        self.oldest_t = max(self.oldest_t or before, before)

    def _target_error(self, t: float, y_star: float) -> float | None:
        """|y* - y_c| against the true ball's crossing at sim time t (None: none to aim at)."""
        state = self.state.at(t)
        if state is None or state["crossing_y"] is None:
            return None
        return _r(abs(y_star - state["crossing_y"]))

    def _plot(self, name: str, t: float, value: float | None) -> None:
        track = self.series[name]
        # One point per PLOT_STEP_S is all a 30 s plot can show (a tenth of a step spare:
        # samples that come every step exactly, give or take rounding, are all kept).
        if track.times and track.times[-1] <= t < track.times[-1] + 0.9 * PLOT_STEP_S:
            return
        track.add(t, value)

    # --- lookups ---

    def at(self, t: float) -> dict[str, Any]:
        """The newest digest of each drawn topic stamped at or before sim time t, and
        level 2's belief as it was when the newest frame was taken (``frame_sensory``:
        what is drawn over that frame, so the picture and its overlay agree)."""
        frame = self.frame.at(t)
        return {
            "state": self.state.at(t),
            "frame": frame,
            "frame_sensory": None if frame is None else self.sensory.at(frame["t"]),
            "sensory": self.sensory.at(t),
            "proprio": self.proprio.at(t),
            "intero": self.intero.at(t),
        }

    def plots(self, t: float, window_s: float = PLOT_WINDOW_S) -> dict[str, Any]:
        """Each series' points in [t - window, t] as [t, value] (value None: a gap)."""
        out: dict[str, Any] = {"t0": _r(t - window_s), "t1": _r(t)}
        for name, track in self.series.items():
            out[name] = [[_r(ti), v] for ti, v in track.between(t - window_s, t)]
        return out

    def game(self, t: float) -> dict[str, Any]:
        """Score and hit rate at sim time t, as the monitor figures them: from the newest
        physics stats when there are any, else counted from the events, with the score of
        the newest state."""
        physics = self.stats.get("physics")
        digest = physics.at(t) if physics is not None else None
        figures = game_from_stats(digest["extra"]) if digest is not None else None
        if figures is not None:
            return figures
        figures = dict(self.events.at(t) or GameTally().figures())
        state = self.state.at(t)
        if state is not None:
            figures["score"] = state["score"]
        return figures

    def recorded_services(self, t: float) -> dict[str, Any]:
        """The services panel of a recording at sim time t: each service's newest stats
        stamped at or before t, 'recorded' while they are fresh, 'silent' once they are
        STALE_PERIODS periods old, 'not yet' before its first."""
        out = {}
        for name in sorted(self.stats):
            digest = self.stats[name].at(t)
            if digest is None:
                out[name] = _service_row("not yet", None, {})
                continue
            fresh = t - digest["t"] <= STALE_PERIODS * STATS_PERIOD_S
            state = "recorded" if fresh else "silent"
            out[name] = _service_row(state, digest["rate_hz"], digest["topics"])
        return out

    def frame_image(self, frame_id: int) -> np.ndarray | None:
        return self.images.get(frame_id)

    def span(self) -> tuple[float, float] | None:
        """(first, last) sim time of the drawn topics (stats aside), or None when empty."""
        if self.oldest_t is None or self.newest_t is None:
            return None
        return self.oldest_t, self.newest_t


# --- the services panel --------------------------------------------------------------------


def _service_row(state: str, rate_hz: float | None, topics: dict[str, Any]) -> dict[str, Any]:
    rows = []
    for name, info in sorted(topics.items(), key=lambda kv: (kv[1].get("dir", ""), kv[0])):
        if name.endswith("/stats"):
            continue
        rows.append(
            {
                "topic": name,
                "dir": info.get("dir", ""),
                "rate_hz": None if info.get("rate_hz") is None else round(info["rate_hz"], 1),
                "drops": info.get("drops", 0),
                "bad": info.get("bad", 0),
                "late": info.get("untimely", 0),
            }
        )
    rate = None if rate_hz is None else round(float(rate_hz), 1)
    return {"state": state, "rate_hz": rate, "topics": rows}


def services_view(monitor_snapshot: dict[str, Any]) -> dict[str, Any]:
    """The services panel from a monitor snapshot (aifpong.monitor's MonitorState): per
    service its state (alive, silent or dead, as the monitor calls it), loop rate and
    per-topic rates, drops, bad and late counts."""
    out = {}
    for name, view in monitor_snapshot.get("services", {}).items():
        if not view.get("alive"):
            state = "dead"
        elif view.get("silent"):
            state = "silent"
        else:
            state = "alive"
        out[name] = _service_row(state, view.get("rate_hz"), view.get("topics") or {})
    return out


# --- the snapshot ----------------------------------------------------------------------------


def snapshot(
    timeline: Timeline,
    t: float | None,
    *,
    mode: str,
    game: dict[str, Any],
    services: dict[str, Any],
    dropped: dict[str, int],
    playback: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One page update at sim time t (None: nothing heard yet): the newest digest of each
    topic, the plots' window, the game figures and services panel, and the messages
    dropped as undecodable, per topic. ``mode`` is "live" or "recording"; a recording's
    ``playback`` holds its start, end, playing and speed."""
    now = {} if t is None else timeline.at(t)
    return {
        "mode": mode,
        "t": None if t is None else _r(t),
        **{name: now.get(name) for name in DRAWN},
        "plots": timeline.plots(t) if t is not None else None,
        "game": _game(game),
        "services": services,
        "dropped": {key: n for key, n in sorted(dropped.items()) if n},
        "dropped_total": sum(dropped.values()),
        "playback": playback,
        "layout": world_layout(),
    }


def _game(figures: dict[str, Any]) -> dict[str, Any]:
    rate = figures.get("hit_rate")
    return {
        "score": figures.get("score"),
        "hit_rate": None if rate is None else round(float(rate), 3),
        "hits": figures.get("hits"),
        "misses": figures.get("misses"),
    }


# --- recordings: the playback clock ---------------------------------------------------------


@dataclass
class Player:
    """A recording's playback position in sim time: paused or playing at ``speed`` times
    real time, between start and end; playing past the end pauses there."""

    start: float
    end: float
    t: float = 0.0
    playing: bool = False
    speed: float = 1.0

    def __post_init__(self) -> None:
        self.t = min(max(self.t, self.start), self.end)

    def advance(self, wall_dt: float) -> bool:
        """Move on by wall_dt seconds of real time; True when the position changed."""
        if not self.playing or wall_dt <= 0:
            return False
        self.t = min(self.t + wall_dt * self.speed, self.end)
        if self.t >= self.end:
            self.playing = False
        return True

    def control(self, command: dict[str, Any]) -> None:
        """Apply one command from the page: play, pause, toggle, seek {t}, speed {speed};
        anything else is ignored (the page is not trusted to send sense)."""
        kind = command.get("cmd")
        if kind == "play":
            if self.t >= self.end:
                self.t = self.start  # play again from the start
            self.playing = True
        elif kind == "pause":
            self.playing = False
        elif kind == "seek" and _finite(command.get("t")):
            self.t = min(max(float(command["t"]), self.start), self.end)
        elif kind == "speed" and _finite(command.get("speed")) and command["speed"] > 0:
            self.speed = min(float(command["speed"]), 16.0)

    def state(self) -> dict[str, Any]:
        return {
            "start": _r(self.start),
            "end": _r(self.end),
            "t": _r(self.t),
            "playing": self.playing,
            "speed": self.speed,
        }


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


# --- frames as pictures ----------------------------------------------------------------------


def frame_png(image: np.ndarray) -> bytes:
    """A grey frame (uint8, rows x cols) as PNG bytes (about 3 kB for the table)."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(
        out, format="PNG", compress_level=1
    )
    return out.getvalue()
