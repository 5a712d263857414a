"""Our bus messages as Foxglove messages: the pure core of `aifpong export --foxglove`,
`aifpong record --foxglove` and `aifpong foxglove` (aifpong/recording/foxglove.py is their shell).

Foxglove decodes no msgpack, so every message becomes one or more messages Foxglove reads:

- the camera frame (``camera/frame``) a ``foxglove.RawImage`` (mono8, 256 x 128) on
  ``/camera/frame``;
- the table as 3D scenes (``foxglove.SceneUpdate``, all in the frame ``table`` = world
  metres, z up): ``/scene/world`` from ``physics/state`` (the table's outline, goal lines
  and walls, both paddles, the true ball), ``/scene/belief`` from ``proprio/belief``
  (level 3's ball and its 2-sigma ellipse, its y* on the player's line, the predicted
  crossing +-2 sigma), ``/scene/intero`` from ``intero/belief`` (level 4's y* +-2 sigma),
  ``/scene/gaze`` from ``sensory/belief`` (the block looked at, the gaze);
- level 2's q(B) a ``foxglove.Grid`` over the table on ``/sensory/q_ball``;
- every message a JSON message (with its JSON schema) on ``/<key>`` (``/stats/<service>``
  for ``<service>/stats``) that the Plot panel charts: named fields for the beliefs and the
  world (``/proprio/belief.ball.x``, ``/intero/belief.y_star``), the schema's own fields for
  the rest (arrays of more than JSON_ARRAY_LIMIT elements left out).

Each conversion depends on the one message alone (and the table's layout), so a file written
live and one exported from the recording of the same bus hold the same bytes. Only one
thing from the Foxglove SDK is used here: its message classes, which do no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import messages as fm

from shared import geometry as geo
from shared import world
from shared.config import PhysicsConfig
from shared.messages import (
    Array,
    Bool,
    Frame,
    Int,
    InteroBelief,
    Json,
    Message,
    Num,
    PhysicsEvent,
    PhysicsState,
    ProprioBelief,
    SensoryBelief,
    Stats,
    Str,
    layout,
)

TABLE_FRAME = "table"  # the scenes' frame: world metres, z up
CAMERA_FRAME = "camera"
# A generic JSON view leaves out arrays longer than this (an image, a pyramid, level 4's
# 2048 coarse ball states): Foxglove plots numbers, and each such array has a better view.
JSON_ARRAY_LIMIT = 64
# Ellipse axes are capped here (m): a lost belief's variance may reach 1e6 m^2, and a
# sphere kilometres wide would swallow the view.
MAX_ELLIPSE_M = 10.0
MIN_SIZE_M = 1e-4  # a degenerate axis still gets a drawable size
GRID_K = 3  # level 2's q(B) lies on the pyramid grid at k = 3 (16 x 32 cells)

TOPIC_FRAME = "/camera/frame"
TOPIC_WORLD = "/scene/world"
TOPIC_BELIEF = "/scene/belief"
TOPIC_INTERO = "/scene/intero"
TOPIC_GAZE = "/scene/gaze"
TOPIC_Q_BALL = "/sensory/q_ball"


@dataclass(frozen=True)
class Table:
    """Where the paddles' lines and the goal lines lie (m): what a scene needs beyond the
    fixed field (shared.geometry) and object sizes (shared.world)."""

    player_x: float = -1.3
    opponent_x: float = 1.3
    goal_x: float = 1.45

    @classmethod
    def of(cls, physics: PhysicsConfig) -> Table:
        """The layout a physics configuration plays on."""
        return cls(physics.player_x, physics.opponent_x, physics.goal_x)


@dataclass(frozen=True)
class Out:
    """One Foxglove message to log: its topic and either a JSON-ready dict (``schema`` its
    JSON schema) or a Foxglove SDK message (``schema`` None: the SDK's own)."""

    topic: str
    message: Any
    schema: dict[str, Any] | None = None


# --- colours ------------------------------------------------------------------------------


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> fm.Color:
    return fm.Color(r=r, g=g, b=b, a=a)


TABLE_LINE = (0.6, 0.6, 0.6, 1.0)
GOAL_LINE = (0.8, 0.3, 0.3, 0.8)
WALL = (0.45, 0.45, 0.5, 1.0)
PLAYER = (0.2, 0.6, 1.0, 1.0)
OPPONENT = (1.0, 0.45, 0.2, 1.0)
BALL = (1.0, 1.0, 1.0, 1.0)
BELIEF = (1.0, 0.8, 0.1, 0.9)
BELIEF_ELLIPSE = (1.0, 0.8, 0.1, 0.25)
Y_STAR = (1.0, 0.1, 0.9, 1.0)  # magenta, as `aifpong video` draws it
CROSSING = (0.1, 0.9, 0.9, 0.8)
INTERO = (0.3, 1.0, 0.3, 0.9)
BLOCK = (0.2, 0.9, 0.2, 1.0)
GAZE = (0.1, 0.9, 0.9, 1.0)


# --- geometry helpers ---------------------------------------------------------------------

IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)  # SDK's default is all zeros


def _stamp(log_time_ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(log_time_ns) // 1_000_000_000, int(log_time_ns) % 1_000_000_000)


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> fm.Pose:
    """A pose at (x, y, z) turned by ``yaw`` (rad) about z."""
    turn = (
        IDENTITY
        if yaw == 0.0
        else fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    )
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)), orientation=turn)


def _size(x: float, y: float, z: float) -> fm.Vector3:
    return fm.Vector3(x=float(x), y=float(y), z=float(z))


def _points(xy: list[tuple[float, float]], z: float = 0.0) -> list[fm.Point3]:
    return [fm.Point3(x=float(x), y=float(y), z=z) for x, y in xy]


def _line(kind: fm.LinePrimitiveLineType, xy, color, thickness: float = 0.01, z: float = 0.0):
    return fm.LinePrimitive(
        type=kind,
        pose=_pose(0.0, 0.0),
        thickness=thickness,
        points=_points(xy, z),
        color=_rgba(*color),
    )


def _cube(x: float, y: float, size: tuple[float, float, float], color, z: float = world.Z):
    return fm.CubePrimitive(pose=_pose(x, y, z), size=_size(*size), color=_rgba(*color))


def _entity(stamp: fm.Timestamp, entity_id: str, **primitives: Any) -> fm.SceneEntity:
    return fm.SceneEntity(timestamp=stamp, frame_id=TABLE_FRAME, id=entity_id, **primitives)


def ellipse_axes(cov: np.ndarray, n_sigma: float = 2.0) -> tuple[float, float, float]:
    """(full length along the major axis, along the minor axis, the major axis's angle from
    x in rad) of the n-sigma ellipse of a 2 x 2 covariance: 2 n sqrt(eigenvalue) each,
    capped at MAX_ELLIPSE_M."""
    sym = (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T) / 2
    values, vectors = np.linalg.eigh(sym)  # ascending: the major axis is the last
    lengths = [
        min(max(2 * n_sigma * math.sqrt(max(float(v), 0.0)), MIN_SIZE_M), MAX_ELLIPSE_M)
        for v in values
    ]
    angle = math.atan2(float(vectors[1, 1]), float(vectors[0, 1]))
    return lengths[1], lengths[0], angle


def _bar(y: float, sd: float, x: float, color, entity_id: str, stamp) -> fm.SceneEntity:
    """A marker at y on the line x: a flat cube, and a line +-2 sd along the line."""
    half = min(2 * sd, MAX_ELLIPSE_M)
    return _entity(
        stamp,
        entity_id,
        cubes=[_cube(x, y, (0.08, 0.012, 0.02), color, z=world.Z + 0.03)],
        lines=[
            _line(
                fm.LinePrimitiveLineType.LineStrip,
                [(x, y - half), (x, y + half)],
                color,
                thickness=0.006,
                z=world.Z + 0.03,
            )
        ],
    )


# --- JSON schemas -------------------------------------------------------------------------

NUMBER = {"type": "number"}
INTEGER = {"type": "integer"}
BOOLEAN = {"type": "boolean"}
STRING = {"type": "string"}
OBJECT = {"type": "object"}


def _obj(title: str | None = None, **props: dict[str, Any]) -> dict[str, Any]:
    """A JSON schema of an object whose properties are all required."""
    body: dict[str, Any] = {"type": "object", "properties": props, "required": list(props)}
    return body if title is None else {"title": title, **body}


def _array(items: dict[str, Any] = NUMBER) -> dict[str, Any]:
    return {"type": "array", "items": items}


XY = _obj(x=NUMBER, y=NUMBER)
MOTION = _obj(x=NUMBER, y=NUMBER, vx=NUMBER, vy=NUMBER)
PADDLE_Y = _obj(y=NUMBER, vy=NUMBER)

STATE_SCHEMA = _obj(
    "aifpong.physics.state",
    t=NUMBER,
    ball=MOTION,
    player=MOTION,
    opponent=MOTION,
    score_player=INTEGER,
    score_opponent=INTEGER,
    serve=INTEGER,
    rally_hits=INTEGER,
    rally_touches=INTEGER,
    in_play=BOOLEAN,
    cmd_t=NUMBER,
    cmd_fresh=BOOLEAN,
)
EVENT_SCHEMA = _obj(
    "aifpong.physics.event",
    t=NUMBER,
    kind=STRING,
    side=STRING,
    serve=INTEGER,
    score_player=INTEGER,
    score_opponent=INTEGER,
    ball=MOTION,
)
PROPRIO_SCHEMA = _obj(
    "aifpong.proprio.belief",
    t=NUMBER,
    ball=MOTION,
    ball_sd=MOTION,
    paddle=PADDLE_Y,
    opponent=PADDLE_Y,
    y_star=NUMBER,
    target_source=STRING,
    free_energy=NUMBER,
    action=NUMBER,
    ball_seen=BOOLEAN,
    evidence_age_s=NUMBER,
    crossing_known=BOOLEAN,
    crossing_y=NUMBER,
    crossing_sd=NUMBER,
    crossing_dt=NUMBER,
    mean=_array(),
)
INTERO_SCHEMA = _obj(
    "aifpong.intero.belief",
    t=NUMBER,
    y_star=NUMBER,
    y_star_var=NUMBER,
    y_star_sd=NUMBER,
    free_energy=NUMBER,
    outcome=STRING,
    target_bin=INTEGER,
    q_target=_array(),
    q_crossing=_array(),
    q_paddle=_array(),
    G=_array(),
    q_pi=_array(),
)
SENSORY_SCHEMA = _obj(
    "aifpong.sensory.belief",
    t=NUMBER,
    fixation=INTEGER,
    fixation_row=INTEGER,
    fixation_col=INTEGER,
    acuity=INTEGER,
    eye=XY,
    eye_world=XY,
    target=XY,
    what=_obj(**{name: NUMBER for name in world.CLASSES}),
    where_cell=INTEGER,
    where_p=NUMBER,
    g_best=_array(),
    fixation_t=NUMBER,
    ball_mean=XY,
    ball_sd=XY,
    block_lo=XY,
    block_hi=XY,
    block_ratio=NUMBER,
    sample_t=NUMBER,
    opponent_seen=BOOLEAN,
    opponent_y=NUMBER,
    opponent_var=NUMBER,
)
STATS_SCHEMA = _obj(
    "aifpong.service.stats",
    t=NUMBER,
    service=STRING,
    rate_hz=NUMBER,
    uptime_s=NUMBER,
    topics=OBJECT,
    extra=OBJECT,
)


def _spec_schema(spec: Any) -> dict[str, Any] | None:
    """The JSON schema of one field of ours in a generic view (None: left out)."""
    if isinstance(spec, Num):
        return NUMBER
    if isinstance(spec, Int):
        return INTEGER
    if isinstance(spec, Bool):
        return BOOLEAN
    if isinstance(spec, Str):
        return STRING
    if isinstance(spec, Json):
        return OBJECT
    if isinstance(spec, Array):
        if _fixed_size(spec) is None or _fixed_size(spec) > JSON_ARRAY_LIMIT:
            return None
        kind = np.dtype(spec.dtype).kind
        items: dict[str, Any] = BOOLEAN if kind == "b" else INTEGER if kind in "iu" else NUMBER
        for _ in spec.shape:
            items = _array(items)
        return items
    return None


def _fixed_size(spec: Array) -> int | None:
    """How many elements an array field holds at most (None: no bound below the limit)."""
    if all(n is not None for n in spec.shape):
        return math.prod(spec.shape)  # type: ignore[arg-type]
    return spec.max_elements if spec.max_elements <= JSON_ARRAY_LIMIT else None


@functools.cache
def generic_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON schema of a message's generic view: its fields but sender and seq, arrays
    over JSON_ARRAY_LIMIT elements left out."""
    props = {}
    for name, spec in layout(cls).specs:
        if name in ("sender", "seq"):
            continue
        schema = _spec_schema(spec)
        if schema is not None:
            props[name] = schema
    return _obj(f"aifpong.{cls.SCHEMA}", **props)


# --- JSON views ---------------------------------------------------------------------------


def _motion(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "vx": float(v[2]), "vy": float(v[3])}


def _xy(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1])}


def _floats(v: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=float).ravel()]


def state_json(msg: PhysicsState) -> dict[str, Any]:
    """physics/state for plotting: the ball and paddles by name, score, serve, rally."""
    return {
        "t": float(msg.t),
        "ball": _motion(msg.ball),
        "player": _motion(msg.player),
        "opponent": _motion(msg.opponent),
        "score_player": int(msg.score_player),
        "score_opponent": int(msg.score_opponent),
        "serve": int(msg.serve),
        "rally_hits": int(msg.rally_hits),
        "rally_touches": int(msg.rally_touches),
        "in_play": bool(msg.in_play),
        "cmd_t": float(msg.cmd_t),
        "cmd_fresh": bool(msg.cmd_fresh),
    }


def event_json(msg: PhysicsEvent) -> dict[str, Any]:
    """physics/event: kind, side, serve, score, where the ball was."""
    return {
        "t": float(msg.t),
        "kind": msg.kind,
        "side": msg.side,
        "serve": int(msg.serve),
        "score_player": int(msg.score_player),
        "score_opponent": int(msg.score_opponent),
        "ball": _motion(msg.ball),
    }


def proprio_json(msg: ProprioBelief) -> dict[str, Any]:
    """proprio/belief for plotting: the believed ball (mean and sd), paddles, y*, F, the
    predicted crossing (its sd), and the whole mean vector."""
    sd = np.sqrt(np.clip(np.diagonal(msg.cov), 0.0, None))
    p, o = ProprioBelief.PADDLE_Y, ProprioBelief.OPPONENT_Y
    return {
        "t": float(msg.t),
        "ball": _motion(msg.mean[:4]),
        "ball_sd": _motion(sd[:4]),
        "paddle": {"y": float(msg.mean[p]), "vy": float(msg.mean[p + 1])},
        "opponent": {"y": float(msg.mean[o]), "vy": float(msg.mean[o + 1])},
        "y_star": float(msg.y_star),
        "target_source": msg.target_source,
        "free_energy": float(msg.free_energy),
        "action": float(msg.action),
        "ball_seen": bool(msg.ball_seen),
        "evidence_age_s": float(msg.evidence_age_s),
        "crossing_known": bool(msg.crossing_known),
        "crossing_y": float(msg.crossing_y),
        "crossing_sd": math.sqrt(float(msg.crossing_var)),
        "crossing_dt": float(msg.crossing_dt),
        "mean": _floats(msg.mean),
    }


def intero_json(msg: InteroBelief) -> dict[str, Any]:
    """intero/belief for plotting: y* and its variance, F, the outcome, the most probable
    target bin and the distributions over the bins (not q_ball: 2048 states)."""
    return {
        "t": float(msg.t),
        "y_star": float(msg.y_star),
        "y_star_var": float(msg.y_star_var),
        "y_star_sd": math.sqrt(float(msg.y_star_var)),
        "free_energy": float(msg.free_energy),
        "outcome": msg.outcome,
        "target_bin": int(np.argmax(msg.q_target)) if len(msg.q_target) else -1,
        "q_target": _floats(msg.q_target),
        "q_crossing": _floats(msg.q_crossing),
        "q_paddle": _floats(msg.q_paddle),
        "G": _floats(msg.G),
        "q_pi": _floats(msg.q_pi),
    }


def sensory_json(msg: SensoryBelief) -> dict[str, Any]:
    """sensory/belief for plotting: the fixation (cell, its row and column, acuity), the
    eye (normalised and in metres), what was seen, the finding (ball mean and sd, block,
    likelihood ratio), the opponent sighting (not q_ball: see the Grid)."""
    _, cols = geo.level_shape(GRID_K)
    eye_x, eye_y = geo.norm_to_world(msg.eye[0], msg.eye[1])
    sd = np.sqrt(np.clip(np.diagonal(msg.ball_cov), 0.0, None))
    return {
        "t": float(msg.t),
        "fixation": int(msg.fixation),
        "fixation_row": int(msg.fixation) // cols,
        "fixation_col": int(msg.fixation) % cols,
        "acuity": int(msg.acuity),
        "eye": _xy(msg.eye),
        "eye_world": {"x": float(eye_x), "y": float(eye_y)},
        "target": _xy(msg.target),
        "what": {name: float(p) for name, p in zip(world.CLASSES, msg.what, strict=True)},
        "where_cell": int(msg.where_cell),
        "where_p": float(msg.where_p),
        "g_best": _floats(msg.g_best),
        "fixation_t": float(msg.fixation_t),
        "ball_mean": _xy(msg.ball_mean),
        "ball_sd": _xy(sd),
        "block_lo": _xy(msg.block_lo),
        "block_hi": _xy(msg.block_hi),
        "block_ratio": float(msg.block_ratio),
        "sample_t": float(msg.sample_t),
        "opponent_seen": bool(msg.opponent_seen),
        "opponent_y": float(msg.opponent_y),
        "opponent_var": float(msg.opponent_var),
    }


def stats_json(msg: Stats) -> dict[str, Any]:
    """<service>/stats: the loop rate, uptime, and the per-topic and extra figures as sent."""
    return {
        "t": float(msg.t),
        "service": msg.service,
        "rate_hz": float(msg.rate_hz),
        "uptime_s": float(msg.uptime_s),
        "topics": msg.topics,
        "extra": msg.extra,
    }


def generic_json(msg: Message) -> dict[str, Any]:
    """Any message as its schema's fields (generic_schema says which), arrays as lists."""
    out: dict[str, Any] = {}
    props = generic_schema(type(msg))["properties"]
    for name in props:
        value = getattr(msg, name)
        out[name] = value.tolist() if isinstance(value, np.ndarray) else value
    return out


# --- scenes, image, grid --------------------------------------------------------------------


def table_entity(table: Table, stamp: fm.Timestamp) -> fm.SceneEntity:
    """The field's outline, its goal lines and the player's paddle line, and both walls."""
    hx, hy = geo.FIELD_HALF_X, geo.FIELD_HALF_Y
    wall_y = hy + world.WALL_HALF_THICKNESS
    wall = (2 * hx, 2 * world.WALL_HALF_THICKNESS, 2 * world.Z)
    return _entity(
        stamp,
        "table",
        lines=[
            _line(
                fm.LinePrimitiveLineType.LineLoop,
                [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)],
                TABLE_LINE,
            ),
            _line(
                fm.LinePrimitiveLineType.LineList,
                [
                    (-table.goal_x, -hy),
                    (-table.goal_x, hy),
                    (table.goal_x, -hy),
                    (table.goal_x, hy),
                ],
                GOAL_LINE,
                thickness=0.005,
            ),
        ],
        cubes=[_cube(0.0, -wall_y, wall, WALL), _cube(0.0, wall_y, wall, WALL)],
    )


def _paddle(side: str, v: np.ndarray, color, stamp) -> fm.SceneEntity:
    size = (2 * world.PADDLE_HALF_THICKNESS, 2 * world.PADDLE_HALF_LENGTH, 2 * world.Z)
    return _entity(stamp, side, cubes=[_cube(v[0], v[1], size, color)])


def world_scene(msg: PhysicsState, table: Table, stamp: fm.Timestamp) -> fm.SceneUpdate:
    """The table, both paddles and the true ball. The table comes with every state, so a
    viewer that joins or seeks late sees it as soon as it sees the ball."""
    d = 2 * world.BALL_RADIUS
    ball = fm.SpherePrimitive(
        pose=_pose(msg.ball[0], msg.ball[1], world.Z), size=_size(d, d, d), color=_rgba(*BALL)
    )
    return fm.SceneUpdate(
        entities=[
            table_entity(table, stamp),
            _paddle("player", msg.player, PLAYER, stamp),
            _paddle("opponent", msg.opponent, OPPONENT, stamp),
            _entity(stamp, "ball", spheres=[ball]),
        ]
    )


def belief_scene(msg: ProprioBelief, table: Table, stamp: fm.Timestamp) -> fm.SceneUpdate:
    """Level 3's ball (a sphere and its 2-sigma ellipse, a flattened sphere), its y* on the
    player's line, and the predicted crossing +-2 sigma while it has one (else removed)."""
    bx, by = float(msg.mean[0]), float(msg.mean[1])
    major, minor, angle = ellipse_axes(msg.cov[:2, :2])
    d = 2 * world.BALL_RADIUS
    ball = _entity(
        stamp,
        "belief_ball",
        spheres=[
            fm.SpherePrimitive(
                pose=_pose(bx, by, world.Z), size=_size(d, d, d), color=_rgba(*BELIEF)
            ),
            fm.SpherePrimitive(
                pose=_pose(bx, by, world.Z, yaw=angle),
                size=_size(major, minor, 0.004),
                color=_rgba(*BELIEF_ELLIPSE),
            ),
        ],
    )
    y_star = _bar(msg.y_star, 0.0, table.player_x, Y_STAR, "y_star", stamp)
    entities, deletions = [ball, y_star], []
    if msg.crossing_known:
        sd = math.sqrt(float(msg.crossing_var))
        entities.append(_bar(msg.crossing_y, sd, table.player_x, CROSSING, "crossing", stamp))
    else:
        deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="crossing"))
    return fm.SceneUpdate(entities=entities, deletions=deletions)


def intero_scene(msg: InteroBelief, table: Table, stamp: fm.Timestamp) -> fm.SceneUpdate:
    """Level 4's y* +-2 sd, just behind the player's line (so level 3's stays visible)."""
    x = table.player_x - 0.08
    sd = math.sqrt(float(msg.y_star_var))
    return fm.SceneUpdate(entities=[_bar(msg.y_star, sd, x, INTERO, "intero_y_star", stamp)])


def gaze_scene(msg: SensoryBelief, stamp: fm.Timestamp) -> fm.SceneUpdate:
    """The block level 2 looked at (outlined) and where the eye is (a cross)."""
    (x0, y0), (x1, y1) = msg.block_lo, msg.block_hi
    ex, ey = (float(v) for v in geo.norm_to_world(msg.eye[0], msg.eye[1]))
    arm = 0.04
    z = 0.01
    return fm.SceneUpdate(
        entities=[
            _entity(
                stamp,
                "block",
                lines=[
                    _line(
                        fm.LinePrimitiveLineType.LineLoop,
                        [(x0, y0), (x1, y0), (x1, y1), (x0, y1)],
                        BLOCK,
                        z=z,
                    )
                ],
            ),
            _entity(
                stamp,
                "gaze",
                lines=[
                    _line(
                        fm.LinePrimitiveLineType.LineList,
                        [(ex - arm, ey), (ex + arm, ey), (ex, ey - arm), (ex, ey + arm)],
                        GAZE,
                        z=z,
                    )
                ],
            ),
        ]
    )


def q_ball_grid(msg: SensoryBelief, stamp: fm.Timestamp) -> fm.Grid:
    """q(B) as a float32 grid over the table: Foxglove's rows run along +y from the pose,
    ours from y = +FIELD_HALF_Y down, so the rows are flipped."""
    rows, cols = msg.q_ball.shape
    cell = 2 * geo.FIELD_HALF_X / cols
    data = np.ascontiguousarray(msg.q_ball[::-1], dtype="<f4").tobytes()
    return fm.Grid(
        timestamp=stamp,
        frame_id=TABLE_FRAME,
        pose=_pose(-geo.FIELD_HALF_X, -geo.FIELD_HALF_Y, 0.002),
        column_count=cols,
        cell_size=fm.Vector2(x=cell, y=2 * geo.FIELD_HALF_Y / rows),
        row_stride=4 * cols,
        cell_stride=4,
        fields=[
            fm.PackedElementField(name="q", offset=0, type=fm.PackedElementFieldNumericType.Float32)
        ],
        data=data,
    )


def frame_image(msg: Frame, stamp: fm.Timestamp) -> fm.RawImage:
    """The grey frame as it is: mono8, row 0 the far wall (y = +FIELD_HALF_Y)."""
    image = np.ascontiguousarray(msg.image, dtype=np.uint8)
    height, width = image.shape
    return fm.RawImage(
        timestamp=stamp,
        frame_id=CAMERA_FRAME,
        width=width,
        height=height,
        encoding="mono8",
        step=width,
        data=image.tobytes(),
    )


# --- the one entry point ------------------------------------------------------------------


def json_topic(key: str, msg: Message) -> str:
    """The JSON channel of a key: /<key>, or /stats/<service> for <service>/stats."""
    if isinstance(msg, Stats) and key.endswith("/stats"):
        return "/stats/" + key[: -len("/stats")]
    return "/" + key


def convert(key: str, msg: Message, log_time_ns: int, table: Table = Table()) -> list[Out]:
    """The Foxglove messages of one of ours received on ``key`` (relative to the prefix) at
    ``log_time_ns``: its JSON view first, then its image, scene or grid (module docstring).
    The Foxglove messages' own timestamps are the log time, as their log times are."""
    stamp = _stamp(log_time_ns)
    topic = json_topic(key, msg)
    if isinstance(msg, PhysicsState):
        return [
            Out(topic, state_json(msg), STATE_SCHEMA),
            Out(TOPIC_WORLD, world_scene(msg, table, stamp)),
        ]
    if isinstance(msg, ProprioBelief):
        return [
            Out(topic, proprio_json(msg), PROPRIO_SCHEMA),
            Out(TOPIC_BELIEF, belief_scene(msg, table, stamp)),
        ]
    if isinstance(msg, InteroBelief):
        return [
            Out(topic, intero_json(msg), INTERO_SCHEMA),
            Out(TOPIC_INTERO, intero_scene(msg, table, stamp)),
        ]
    if isinstance(msg, SensoryBelief):
        return [
            Out(topic, sensory_json(msg), SENSORY_SCHEMA),
            Out(TOPIC_GAZE, gaze_scene(msg, stamp)),
            Out(TOPIC_Q_BALL, q_ball_grid(msg, stamp)),
        ]
    if isinstance(msg, Frame):
        # The frame's eye and acuity are sensory/belief's too; the image is what it adds.
        return [Out(TOPIC_FRAME, frame_image(msg, stamp))]
    if isinstance(msg, PhysicsEvent):
        return [Out(topic, event_json(msg), EVENT_SCHEMA)]
    if isinstance(msg, Stats):
        return [Out(topic, stats_json(msg), STATS_SCHEMA)]
    return [Out(topic, generic_json(msg), generic_schema(type(msg)))]
