"""The one owner of message schemas and their msgpack codec.

Every payload is a msgpack map holding the envelope ``schema`` (name), ``v`` (version),
``sender``, ``seq`` and ``t`` (physics sim time of the newest input used), plus the fields of
its schema. numpy arrays travel as a msgpack extension (code 1) wrapping
``[dtype, shape, bytes]``. Decoding is strict: an unknown schema or version, a missing or
extra field, a wrong type, a wrong shape, a non-finite number or an oversized payload raises
:class:`MessageError` with a message naming the field; nothing else escapes the decoder.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

MAX_PAYLOAD_BYTES = 4 * 1024 * 1024  # a full float32 pyramid of 256x128 is 128 kB
MAX_ARRAY_ELEMENTS = 1 << 20
MAX_STRING = 256
MAX_JSON_ITEMS = 4096
ARRAY_EXT = 1
# Physical bounds: a finite value far outside them is as wrong as a NaN (a forged or corrupt
# message) and would wreck a filter as surely. World positions (m) and velocities (m/s);
# variances (m^2, (m/s)^2); sim times (s, about 30 years); normalised image coordinates.
WORLD_BOUND = 100.0
VARIANCE_BOUND = 1e6
MAX_SIM_T = 1e9
NORM_BOUND = 10.0
_ALLOWED_DTYPES = {"<f4", "<f8", "|u1", "<i2", "<i4", "<i8", "|i1", "|b1"}


class MessageError(ValueError):
    """A payload that does not decode to a valid message of the expected schema."""


# --- field specifications -----------------------------------------------------------


@dataclass(frozen=True)
class Num:
    """A finite float within [lo, hi]."""

    lo: float = -math.inf
    hi: float = math.inf


@dataclass(frozen=True)
class Int:
    """An integer within [lo, hi]."""

    lo: int = -(2**62)
    hi: int = 2**62


@dataclass(frozen=True)
class Str:
    """A short string, optionally one of a fixed set."""

    choices: tuple[str, ...] | None = None
    max_len: int = MAX_STRING


@dataclass(frozen=True)
class Bool:
    """A boolean."""


@dataclass(frozen=True)
class Array:
    """A numpy array: dtype kind, shape pattern (None = any length), element bounds."""

    dtype: str
    shape: tuple[int | None, ...]
    finite: bool = True
    max_elements: int = MAX_ARRAY_ELEMENTS
    bound: float = math.inf  # every element within [-bound, bound]


@dataclass(frozen=True)
class Json:
    """A nested map/list of str, int, finite float, bool, None (stats, config, summaries)."""

    max_items: int = MAX_JSON_ITEMS


def spec(kind: Any, **kwargs) -> Any:
    """A dataclass field carrying its wire specification in metadata."""
    return field(metadata={"spec": kind}, **kwargs)


# --- the message base ------------------------------------------------------------------


@dataclass(kw_only=True)
class Message:
    """Envelope shared by every schema: sender, sequence number, sim time t (s)."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    sender: str = spec(Str(), default="")
    seq: int = spec(Int(0), default=0)
    t: float = spec(Num(0.0, MAX_SIM_T), default=0.0)

    def fields(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name, _ in layout(type(self)).specs}

    def check_together(self) -> None:
        """Rules between fields (run after every field passed its own spec); raise
        MessageError naming the fields. Most schemas have none."""


REGISTRY: dict[str, type[Message]] = {}


@dataclass(frozen=True)
class Layout:
    """A schema's fields, computed once per class (the codec is on every hot path)."""

    specs: tuple[tuple[str, Any], ...]  # (field name, wire spec) in declaration order
    names: frozenset[str]
    required: frozenset[str]  # fields without a default


_LAYOUTS: dict[type, Layout] = {}


def layout(cls: type[Message]) -> Layout:
    """The cached field layout of a schema class."""
    found = _LAYOUTS.get(cls)
    if found is None:
        fields = dataclasses.fields(cls)
        found = Layout(
            specs=tuple((f.name, f.metadata["spec"]) for f in fields),
            names=frozenset(f.name for f in fields),
            required=frozenset(
                f.name
                for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            ),
        )
        _LAYOUTS[cls] = found
    return found


def schema(cls: type[Message]) -> type[Message]:
    """Class decorator: register a message schema under its SCHEMA name."""
    if not cls.SCHEMA or cls.SCHEMA in REGISTRY:
        raise TypeError(f"schema name missing or duplicated: {cls.SCHEMA!r}")
    REGISTRY[cls.SCHEMA] = cls
    return cls


# --- schemas -------------------------------------------------------------------------


@schema
@dataclass(kw_only=True)
class PhysicsState(Message):
    """Level 0 world state at sim time t (world metres, m/s)."""

    SCHEMA: ClassVar[str] = "physics.state"
    ball: np.ndarray = spec(Array("f8", (4,), bound=WORLD_BOUND))  # x, y, vx, vy
    player: np.ndarray = spec(Array("f8", (4,), bound=WORLD_BOUND))  # x, y, vx, vy
    opponent: np.ndarray = spec(Array("f8", (4,), bound=WORLD_BOUND))  # x, y, vx, vy
    score_player: int = spec(Int(0))
    score_opponent: int = spec(Int(0))
    serve: int = spec(Int(0))  # serve (rally) number, from 1
    rally_hits: int = spec(Int(0))  # player hits in the current rally
    # contacts the player's paddle felt in the current rally: its hits, and meetings with its
    # end edge that did not turn the ball (its touch sense; level 3 reads it)
    rally_touches: int = spec(Int(0))
    in_play: bool = spec(Bool())
    cmd_t: float = spec(Num(-1.0, MAX_SIM_T))  # t stamp of the paddle command in force (-1: none)
    cmd_fresh: bool = spec(Bool())  # False when the command timed out (treated as zero)


EVENT_KINDS = ("serve", "hit", "wall", "point", "timeout")
SIDES = ("player", "opponent", "none")


@schema
@dataclass(kw_only=True)
class PhysicsEvent(Message):
    """A discrete game event: serve, hit (by side), wall, point (won by side), timeout."""

    SCHEMA: ClassVar[str] = "physics.event"
    kind: str = spec(Str(EVENT_KINDS))
    side: str = spec(Str(SIDES))
    serve: int = spec(Int(0))
    score_player: int = spec(Int(0))
    score_opponent: int = spec(Int(0))
    ball: np.ndarray = spec(Array("f8", (4,), bound=WORLD_BOUND))


@schema
@dataclass(kw_only=True)
class PlayerSense(Message):
    """What the player senses of itself at sim time t, published with each world state:
    its own paddle (proprioception), the contacts its paddle felt, and the scoreboard.
    Nothing of the ball or the opponent: those it must see."""

    SCHEMA: ClassVar[str] = "physics.sense"
    paddle: np.ndarray = spec(Array("f8", (4,), bound=WORLD_BOUND))  # x, y, vx, vy
    # contacts its paddle felt in the current rally (hits, and meetings with its end edge
    # that did not turn the ball)
    rally_touches: int = spec(Int(0))
    serve: int = spec(Int(0))  # the scoreboard: serve (rally) number, from 1
    in_play: bool = spec(Bool())
    score_player: int = spec(Int(0))
    score_opponent: int = spec(Int(0))


SCORE_KINDS = ("serve", "hit", "point", "timeout")


@schema
@dataclass(kw_only=True)
class ScoreEvent(Message):
    """The scoreboard's events as the player learns of them: a serve, its own hit (a felt
    touch that returned the ball: side is always "player"), a point (won by side), a
    timeout. No ball position and no wall bounces: where the ball goes it must see."""

    SCHEMA: ClassVar[str] = "physics.score"
    kind: str = spec(Str(SCORE_KINDS))
    side: str = spec(Str(SIDES))
    serve: int = spec(Int(0))
    score_player: int = spec(Int(0))
    score_opponent: int = spec(Int(0))


@schema
@dataclass(kw_only=True)
class PaddleCmd(Message):
    """Player paddle velocity command (m/s); physics clips it to the speed limit."""

    SCHEMA: ClassVar[str] = "physics.cmd.paddle"
    vy: float = spec(Num(-100.0, 100.0))
    vx: float = spec(Num(-100.0, 100.0), default=0.0)


@schema
@dataclass(kw_only=True)
class EyeCmd(Message):
    """Eye velocity command (normalised units / s) and acuity h in 1..5."""

    SCHEMA: ClassVar[str] = "camera.cmd.eye"
    vx: float = spec(Num(-1000.0, 1000.0))
    vy: float = spec(Num(-1000.0, 1000.0))
    acuity: int = spec(Int(1, 5))


@schema
@dataclass(kw_only=True)
class Fovea(Message):
    """Foveal sample: triplets (H, V, D) of levels k = acuity..5 under the eye e.

    ``cells`` rows are (k, row, col); ``coeffs`` rows the matching triplets. ``frame_t`` is
    the sim time of the frame the sample was taken from.
    """

    SCHEMA: ClassVar[str] = "camera.fovea"
    eye: np.ndarray = spec(Array("f8", (2,), bound=NORM_BOUND))
    eye_velocity: np.ndarray = spec(Array("f8", (2,), bound=1e4))
    acuity: int = spec(Int(1, 5))
    cells: np.ndarray = spec(Array("i2", (None, 3), max_elements=15))
    coeffs: np.ndarray = spec(Array("f4", (None, 3), max_elements=15))
    frame_t: float = spec(Num(0.0, MAX_SIM_T))

    def check_together(self) -> None:
        if len(self.cells) != len(self.coeffs):
            raise MessageError(
                f"{self.SCHEMA}: {len(self.cells)} cells but {len(self.coeffs)} triplets"
            )


@schema
@dataclass(kw_only=True)
class Frame(Message):
    """A grey camera frame (uint8, 128 x 256) for monitoring and recording."""

    SCHEMA: ClassVar[str] = "camera.frame"
    image: np.ndarray = spec(Array("u1", (128, 256)))
    eye: np.ndarray = spec(Array("f8", (2,), bound=NORM_BOUND))
    acuity: int = spec(Int(1, 5))


@schema
@dataclass(kw_only=True)
class Pyramid(Message):
    """The Haar pyramid of one frame: approximation cA5 and details (3, rows_k, cols_k)."""

    SCHEMA: ClassVar[str] = "camera.pyramid"
    approx: np.ndarray = spec(Array("f4", (4, 8)))
    detail1: np.ndarray = spec(Array("f4", (3, 64, 128)))
    detail2: np.ndarray = spec(Array("f4", (3, 32, 64)))
    detail3: np.ndarray = spec(Array("f4", (3, 16, 32)))
    detail4: np.ndarray = spec(Array("f4", (3, 8, 16)))
    detail5: np.ndarray = spec(Array("f4", (3, 4, 8)))


@schema
@dataclass(kw_only=True)
class SensoryBelief(Message):
    """Level 2's belief after a fixation (sim time t: the newest sample it used).

    ``q_ball`` is q(B) over the level-3 grid (16 x 32, row 0 at y = +0.75); ``fixation``
    (flat cell index) and ``acuity`` the fixation (L, h) just ended, ``target`` its
    normalised eye target and ``eye`` the believed eye position; ``what`` the recognised
    class distribution of its sample (background, ball, player, opponent; all 0 when no
    sample landed) and ``where_cell`` / ``where_p`` the BMR posterior's mode over the cells
    the eye may have landed on; ``g_best`` the lowest expected free energies; ``fixation_t``
    when the fixation began.

    Level 3's ball evidence, the finding's own (never q(B)'s moments, which hold the prior
    level 3 gave and would count it twice): ``ball_mean`` (m) and ``ball_cov`` (m^2), where
    the sample located the ball when it saw it (else the moments of the widened block, a
    position uniform over it); ``block_lo`` / ``block_hi`` (m) the world corners (min x,
    min y), (max x, max y) of the block looked at, and ``block_ratio`` the finding's
    likelihood ratio p(what | ball in block) / p(what | ball elsewhere) (below 1: a
    negative finding; 1: no sample landed); ``sample_t`` the sim time of the frame the
    finding came from.

    The opponent's paddle, which no level feels: ``opponent_seen`` when the sample showed it
    (the locator's posterior that it lies in the sample's cells at least 0.9), and then
    ``opponent_y`` (m) and ``opponent_var`` (m^2), the moments of its y from the sample,
    the finding's own evidence as the ball's is (0 and 0 when not seen).
    """

    SCHEMA: ClassVar[str] = "sensory.belief"
    q_ball: np.ndarray = spec(Array("f4", (16, 32), bound=1.0))
    fixation: int = spec(Int(0, 511))
    acuity: int = spec(Int(1, 5))
    target: np.ndarray = spec(Array("f8", (2,), bound=NORM_BOUND))
    eye: np.ndarray = spec(Array("f8", (2,), bound=NORM_BOUND))
    what: np.ndarray = spec(Array("f8", (4,), bound=1.0))
    where_cell: int = spec(Int(0, 511))
    where_p: float = spec(Num(0.0, 1.0))
    g_best: np.ndarray = spec(Array("f8", (None,), max_elements=16, bound=1e6))
    fixation_t: float = spec(Num(0.0, MAX_SIM_T))
    ball_mean: np.ndarray = spec(Array("f8", (2,), bound=WORLD_BOUND))
    ball_cov: np.ndarray = spec(Array("f8", (2, 2), bound=VARIANCE_BOUND))
    sample_t: float = spec(Num(0.0, MAX_SIM_T))
    block_lo: np.ndarray = spec(Array("f8", (2,), bound=WORLD_BOUND))
    block_hi: np.ndarray = spec(Array("f8", (2,), bound=WORLD_BOUND))
    block_ratio: float = spec(Num(0.0, 1e12))
    opponent_seen: bool = spec(Bool(), default=False)
    opponent_y: float = spec(Num(-WORLD_BOUND, WORLD_BOUND), default=0.0)
    opponent_var: float = spec(Num(0.0, VARIANCE_BOUND), default=0.0)

    def check_together(self) -> None:
        if self.opponent_seen and not self.opponent_var > 0.0:
            raise MessageError(f"{self.SCHEMA}: an opponent sighting needs a positive variance")
        if (self.block_hi <= self.block_lo).any():
            raise MessageError(f"{self.SCHEMA}: block_hi must exceed block_lo")
        if self.ball_cov[0, 0] < 0 or self.ball_cov[1, 1] < 0:
            raise MessageError(f"{self.SCHEMA}: a negative variance in ball_cov")
        if self.q_ball.min() < 0:
            raise MessageError(f"{self.SCHEMA}: q_ball has a negative probability")


TARGET_SOURCES = ("tracking", "prediction", "intero")
MAX_PREDICTIONS = 16


@schema
@dataclass(kw_only=True)
class ProprioBelief(Message):
    """Level 3's belief at sim time t: the state of the game and where the ball will be.

    ``mean`` and ``cov`` are the order-0 posterior moments of x = [bx, by, bvx, bvy, py,
    pvy, oy, ovy] (m, m/s), the ball's block those of its evidence embedding (the
    filtering estimate the generalised filter takes as data); ``y_star`` the paddle target
    in force and where it came from; ``free_energy`` F of the step; ``action`` the paddle
    velocity sent; ``evidence_age_s`` the time since the last ball evidence. ``pred_t``
    (sim times, s), ``pred_mean`` (m) and ``pred_cov`` (m^2) predict the ball position at
    level 2's next fixation times: its empirical prior over the ball cell. ``crossing_known``
    when the ball is predicted at the player's paddle line: there at y ~ N(``crossing_y``,
    ``crossing_var``) (m, m^2), ``crossing_dt`` (s) after t (walls folded, a return by the
    opponent on the way): the evidence level 4 reads its crossing bin from.
    """

    SCHEMA: ClassVar[str] = "proprio.belief"
    # Where the paddles' y lie in mean and cov, for the levels that read them.
    PADDLE_Y: ClassVar[int] = 4
    OPPONENT_Y: ClassVar[int] = 6
    mean: np.ndarray = spec(Array("f8", (8,), bound=WORLD_BOUND))
    cov: np.ndarray = spec(Array("f8", (8, 8), bound=VARIANCE_BOUND))
    y_star: float = spec(Num(-WORLD_BOUND, WORLD_BOUND))
    target_source: str = spec(Str(TARGET_SOURCES))
    free_energy: float = spec(Num())
    action: float = spec(Num(-100.0, 100.0))
    ball_seen: bool = spec(Bool())
    evidence_age_s: float = spec(Num(0.0, MAX_SIM_T))
    pred_t: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_PREDICTIONS, bound=MAX_SIM_T))
    pred_mean: np.ndarray = spec(
        Array("f8", (None, 2), max_elements=2 * MAX_PREDICTIONS, bound=WORLD_BOUND)
    )
    pred_cov: np.ndarray = spec(
        Array("f8", (None, 2, 2), max_elements=4 * MAX_PREDICTIONS, bound=VARIANCE_BOUND)
    )
    crossing_known: bool = spec(Bool(), default=False)
    crossing_y: float = spec(Num(-WORLD_BOUND, WORLD_BOUND), default=0.0)
    crossing_var: float = spec(Num(0.0, VARIANCE_BOUND), default=0.0)
    crossing_dt: float = spec(Num(0.0, MAX_SIM_T), default=0.0)

    def check_together(self) -> None:
        k = len(self.pred_t)
        if len(self.pred_mean) != k or len(self.pred_cov) != k:
            raise MessageError(f"{self.SCHEMA}: pred_t, pred_mean and pred_cov lengths differ")
        if self.cov.diagonal().min() < 0 or (k and self.pred_cov[:, [0, 1], [0, 1]].min() < 0):
            raise MessageError(f"{self.SCHEMA}: a negative variance in cov or pred_cov")


INTERO_OUTCOMES = ("nothing", "hit", "miss")
MAX_INTERO_STATES = 1 << 16
MAX_TARGET_BINS = 64


@schema
@dataclass(kw_only=True)
class InteroBelief(Message):
    """Level 4's belief at sim time t: the coarse game and the paddle target it chose.

    ``q_ball`` is q(s) over the coarse ball states (flat (ix ny + iy) nh + ih, shape given
    by ``grid`` = (nx, ny, nh)); ``q_crossing`` q(c) over the bins of where the ball will
    cross the paddle line (as many as the paddle bins, edges midway between their centres);
    ``q_paddle`` q(p) over the paddle bins; ``q_target`` the
    probability of each target bin (the policy posterior's action marginal), ``y_star`` its
    Bayesian model average refined within the crossing's bin, sum_u q(u) y_u + sum_c q(c)
    r_c (m; r_c where in bin c the crossing lies) and ``y_star_var`` its variance (m^2: the
    spread of q(u) over the bins plus a bin's own w^2 / 12), level 3's prior on its
    target; ``G`` and ``q_pi`` per
    policy (policy u holds target bin u); ``outcome`` the interoceptive outcome of the step;
    ``free_energy`` F of the state inference.
    """

    SCHEMA: ClassVar[str] = "intero.belief"
    grid: np.ndarray = spec(Array("<i4", (3,)))
    q_ball: np.ndarray = spec(Array("f4", (None,), max_elements=MAX_INTERO_STATES, bound=1.0))
    q_crossing: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_TARGET_BINS, bound=1.0))
    q_paddle: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_TARGET_BINS, bound=1.0))
    q_target: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_TARGET_BINS, bound=1.0))
    y_star: float = spec(Num(-10.0, 10.0))
    y_star_var: float = spec(Num(0.0, 100.0))
    G: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_TARGET_BINS, bound=1e6))
    q_pi: np.ndarray = spec(Array("f8", (None,), max_elements=MAX_TARGET_BINS, bound=1.0))
    outcome: str = spec(Str(INTERO_OUTCOMES))
    free_energy: float = spec(Num())

    def check_together(self) -> None:
        if self.grid.min() < 1 or int(np.prod(self.grid)) != len(self.q_ball):
            raise MessageError(f"{self.SCHEMA}: q_ball does not match grid {self.grid.tolist()}")
        k = len(self.q_target)
        if len(self.G) != k or len(self.q_pi) != k or len(self.q_paddle) != k:
            raise MessageError(f"{self.SCHEMA}: q_paddle, q_target, G and q_pi lengths differ")
        if len(self.q_crossing) != k:
            raise MessageError(f"{self.SCHEMA}: q_crossing and q_target lengths differ")


@schema
@dataclass(kw_only=True)
class Stats(Message):
    """A service's health: loop rate, per-topic counters and latencies, extra figures."""

    SCHEMA: ClassVar[str] = "service.stats"
    service: str = spec(Str())
    rate_hz: float = spec(Num(0.0))
    uptime_s: float = spec(Num(0.0))
    topics: dict = spec(Json())
    extra: dict = spec(Json())


@schema
@dataclass(kw_only=True)
class Info(Message):
    """A free-form reply (a service's config, a summary) as a JSON-like map."""

    SCHEMA: ClassVar[str] = "service.info"
    body: dict = spec(Json())


# --- codec -----------------------------------------------------------------------------


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        body = _packers()[1].pack([arr.dtype.str, list(arr.shape), arr.tobytes()])
        return msgpack.ExtType(ARRAY_EXT, body)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_PACKERS = threading.local()


def _packers() -> tuple[msgpack.Packer, msgpack.Packer]:
    """This thread's (message, array body) packers, the same bytes as ``msgpack.packb``.

    Made once per thread: making a Packer costs more than packing a small message (its
    buffer), and one must not be shared between threads (a queryable answers on Zenoh's).
    A pack that raises leaves its packer empty, ready for the next.
    """
    found = getattr(_PACKERS, "pair", None)
    if found is None:
        found = _PACKERS.pair = (
            msgpack.Packer(default=_pack_default, use_bin_type=True),
            msgpack.Packer(use_bin_type=True),
        )
    return found


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message: envelope + fields, arrays as extension 1."""
    validate(msg)
    body = {"schema": msg.SCHEMA, "v": msg.VERSION, **msg.fields()}
    return _packers()[0].pack(body)


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise MessageError(f"unknown msgpack extension type {code}")
    try:
        dtype, shape, raw = msgpack.unpackb(data, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise MessageError(f"malformed array: {exc}") from None
    itemsize = _ITEMSIZES.get(dtype) if type(dtype) is str else None
    if itemsize is None:
        raise MessageError(f"array dtype {dtype!r} not allowed")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise MessageError("array shape must be a list of non-negative ints")
    size = math.prod(shape)
    if len(shape) > 4 or size > MAX_ARRAY_ELEMENTS:
        raise MessageError(f"array shape {shape} too large")
    if not isinstance(raw, bytes) or len(raw) != size * itemsize:
        raise MessageError("array byte count does not match dtype and shape")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


# Bytes per element of each allowed dtype.
_ITEMSIZES = {name: np.dtype(name).itemsize for name in _ALLOWED_DTYPES}


def decode(payload: bytes, expected: type[Message] | None = None) -> Message:
    """Decode and validate a payload; raise MessageError on anything wrong.

    With ``expected`` the schema name must match it; otherwise any registered schema.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError("payload must be bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, ext_hook=_unpack_array, strict_map_key=True)
    except MessageError:
        raise
    except Exception as exc:  # msgpack raises many types on garbage; all mean "bad bytes"
        raise MessageError(f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(body, dict):
        raise MessageError("payload is not a map")
    name, version = body.pop("schema", None), body.pop("v", None)
    cls = REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise MessageError(f"unknown schema {name!r}")
    if expected is not None and cls is not expected:
        raise MessageError(f"expected schema {expected.SCHEMA!r}, got {name!r}")
    if version != cls.VERSION:
        raise MessageError(f"{name}: version {version!r} not supported (want {cls.VERSION})")
    fields = layout(cls)
    extra = set(body) - fields.names
    if extra:
        raise MessageError(f"{name}: unknown fields {sorted(map(str, extra))}")
    missing = fields.required - set(body)
    if missing:
        raise MessageError(f"{name}: missing fields {sorted(missing)}")
    msg = cls(**body)
    validate(msg)
    return msg


# --- in-process delivery ---------------------------------------------------------------

# Arrays larger than this in all go through the bytes (see received): below it a payload
# cannot reach MAX_PAYLOAD_BYTES, whose check then never fires.
_RECEIVED_ARRAY_BYTES = MAX_PAYLOAD_BYTES // 2


def received(msg: Message) -> Message:
    """The message a subscriber decodes from ``encode(msg)``, built without the bytes.

    ``msg`` must have passed :func:`validate` (what ``encode`` checks). The result equals
    ``decode(encode(msg))`` field by field, value and type: numpy scalars become Python
    ones (as msgpack packs them), arrays read-only C-ordered copies of the same dtype and
    shape (as ``np.frombuffer`` gives), and a dtype or shape the decoder refuses raises
    :class:`MessageError` as it would. Validating the result again (as ``decode`` does)
    is skipped: its values are those just validated. Two cases take the real codec, since
    only the bytes decide them: a schema with a :class:`Json` field (nested values whose
    msgpack form is not mirrored here) and arrays of more than half MAX_PAYLOAD_BYTES
    (whose payload might exceed the limit; below it, the envelope, bounded strings and
    scalars cannot make up the other half).
    """
    cls = type(msg)
    plan = _RECEIVED_PLANS.get(cls)
    if plan is None:
        specs = layout(cls).specs
        plan = _RECEIVED_PLANS[cls] = (
            any(type(kind) is Json for _, kind in specs),
            tuple((name, type(kind) is Array) for name, kind in specs),
        )
    has_json, names = plan
    if has_json:
        return decode(encode(msg), cls)
    fields: dict[str, Any] = {}
    array_bytes = 0
    for name, is_array in names:
        value = getattr(msg, name)
        if is_array:
            value = _received_array(value)
            array_bytes += value.nbytes
        else:
            value = _received_scalar(value)
        fields[name] = value
    if array_bytes > _RECEIVED_ARRAY_BYTES:
        return decode(encode(msg), cls)
    return cls(**fields)


# Per schema: (has a Json field, ((field name, is an array), ...)).
_RECEIVED_PLANS: dict[type, tuple[bool, tuple[tuple[str, bool], ...]]] = {}


def _received_scalar(value: Any) -> Any:
    """A Num, Int, Bool or Str value as msgpack returns it: the plain Python type."""
    if isinstance(value, np.generic):
        return value.item()
    kind = type(value)
    if kind is bool or kind is int or kind is float or kind is str:
        return value
    if isinstance(value, bool | int | float | str):  # a subclass packs as its base
        base = next(t for t in (bool, int, float, str) if isinstance(value, t))
        return base(value)
    return value


def _received_array(value: np.ndarray) -> np.ndarray:
    """A read-only C-ordered copy, refused as _unpack_array refuses its header."""
    dtype = value.dtype.str
    if dtype not in _ALLOWED_DTYPES:
        raise MessageError(f"array dtype {dtype!r} not allowed")
    if value.ndim > 4 or value.size > MAX_ARRAY_ELEMENTS:
        raise MessageError(f"array shape {list(value.shape)} too large")
    out = np.array(value, order="C", copy=True)
    out.flags.writeable = False
    return out


# --- validation ------------------------------------------------------------------------


def validate(msg: Message) -> None:
    """Check every field of msg against its spec; raise MessageError naming the field."""
    cls = type(msg)
    plan = _VALIDATION_PLANS.get(cls)
    if plan is None:
        plan = _VALIDATION_PLANS[cls] = _validation_plan(cls)
    for name, check, kind in plan:
        value = getattr(msg, name)
        if check is None:  # Json, nested: it names the path inside the value itself
            _check_json(f"{msg.SCHEMA}.{name}", value, [kind.max_items], depth=0)
            continue
        problem = check(kind, value)
        if problem is not None:
            raise MessageError(f"{msg.SCHEMA}.{name}: {problem}")
    msg.check_together()


def _validation_plan(cls: type[Message]) -> tuple[tuple[str, Any, Any], ...]:
    """(field name, its check (None for Json), its spec) of each field, in order."""
    plan = []
    for name, kind in layout(cls).specs:
        if type(kind) is Json:
            plan.append((name, None, kind))
            continue
        check = _CHECKS.get(type(kind))
        if check is None:  # pragma: no cover - a programming error in a schema
            raise TypeError(f"{cls.SCHEMA}.{name}: unknown spec {kind!r}")
        plan.append((name, check, kind))
    return tuple(plan)


# Per schema: its validation plan (the checks run on every message on every hot path).
_VALIDATION_PLANS: dict[type, tuple[tuple[str, Any, Any], ...]] = {}


# Each check returns None for a good value, else what is wrong with it (validate prefixes
# the field's name only then: this runs on every message on every hot path).


def _check_num(kind: Num, value: Any) -> str | None:
    if type(value) is float:  # the common case, decided without the isinstance chain
        if kind.lo <= value <= kind.hi and value - value == 0.0:  # x - x is 0 iff finite
            return None
    elif isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        return f"expected a number, got {type(value).__name__}"
    if not math.isfinite(value) or not kind.lo <= value <= kind.hi:
        return f"{value!r} not finite in [{kind.lo}, {kind.hi}]"
    return None


def _check_int(kind: Int, value: Any) -> str | None:
    if type(value) is int:  # the common case (a bool is not one: its type is bool)
        pass
    elif isinstance(value, bool) or not isinstance(value, int | np.integer):
        return f"expected an integer, got {type(value).__name__}"
    if not kind.lo <= value <= kind.hi:
        return f"{value} outside [{kind.lo}, {kind.hi}]"
    return None


def _check_bool(kind: Bool, value: Any) -> str | None:
    if type(value) is not bool and not isinstance(value, np.bool_):
        return f"expected a boolean, got {type(value).__name__}"
    return None


def _check_str(kind: Str, value: Any) -> str | None:
    if not isinstance(value, str) or len(value) > kind.max_len:
        return f"expected a string of at most {kind.max_len} chars"
    if kind.choices is not None and value not in kind.choices:
        return f"{value!r} not one of {kind.choices}"
    return None


_DTYPES: dict[str, np.dtype] = {}


def _check_array(kind: Array, value: Any) -> str | None:
    if not isinstance(value, np.ndarray):
        return f"expected an array, got {type(value).__name__}"
    want = _DTYPES.get(kind.dtype)
    if want is None:
        want = _DTYPES[kind.dtype] = np.dtype(kind.dtype)
    got = value.dtype
    if got is not want and (got.kind != want.kind or got.itemsize != want.itemsize):
        return f"dtype {got} != {want}"
    shape = value.shape
    if shape != kind.shape:  # equal: a fixed pattern met; else a free length, or wrong
        if len(shape) != len(kind.shape):
            return f"shape {shape} does not match {kind.shape}"
        for have, need in zip(shape, kind.shape, strict=True):
            if need is not None and have != need:
                return f"shape {shape} does not match {kind.shape}"
    if value.size > kind.max_elements:
        return f"{value.size} elements exceed {kind.max_elements}"
    if value.size <= _SHORT_ARRAY and (kind.finite or got.kind != "f"):
        return _check_short_values(kind, got.kind == "f", value.ravel().tolist())
    # A finite sum means every element is finite; only a non-finite (or overflowing) sum
    # needs the element-wise look.
    finite_sum = not (kind.finite and got.kind == "f") or math.isfinite(value.sum())
    if not finite_sum and not np.isfinite(value).all():
        return "contains NaN or infinity"
    bound = kind.bound
    if bound < math.inf and value.size and (value.max() > bound or value.min() < -bound):
        return f"an element outside [-{bound:g}, {bound:g}]"
    return None


# Up to this many elements Python's sum, max and min over the list beat numpy's reductions
# (about a microsecond each, three per array, on every message).
_SHORT_ARRAY = 64


def _check_short_values(kind: Array, floating: bool, values: list) -> str | None:
    """_check_array's value checks on a short array's elements as Python numbers: the
    same answers, NaN included, since a NaN is caught before the bounds are compared (the
    callers send non-finite kinds, where max and min would meet a NaN, to numpy)."""
    finite_sum = not (kind.finite and floating) or math.isfinite(sum(values))
    if not finite_sum and not all(map(math.isfinite, values)):
        return "contains NaN or infinity"
    bound = kind.bound
    if bound < math.inf and values and (max(values) > bound or min(values) < -bound):
        return f"an element outside [-{bound:g}, {bound:g}]"
    return None


_CHECKS: dict[type, Callable[[Any, Any], str | None]] = {
    Num: _check_num,
    Int: _check_int,
    Bool: _check_bool,
    Str: _check_str,
    Array: _check_array,
}


def _check_json(where: str, value: Any, budget: list[int], depth: int) -> None:
    budget[0] -= 1
    if budget[0] < 0 or depth > 8:
        raise MessageError(f"{where}: nested value too large or too deep")
    if value is None or isinstance(value, bool | int | str):
        if isinstance(value, str) and len(value) > 4 * MAX_STRING:
            raise MessageError(f"{where}: string too long")
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise MessageError(f"{where}: contains NaN or infinity")
        return
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_json(f"{where}[{i}]", item, budget, depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise MessageError(f"{where}: map keys must be strings")
            _check_json(f"{where}.{key}", item, budget, depth + 1)
        return
    raise MessageError(f"{where}: {type(value).__name__} not allowed")


def to_jsonable(msg: Message) -> dict[str, Any]:
    """A JSON-ready dict of a message (arrays as nested lists), for `aifpong echo --json`."""
    out: dict[str, Any] = {"schema": msg.SCHEMA, "v": msg.VERSION}
    for name, value in msg.fields().items():
        out[name] = value.tolist() if isinstance(value, np.ndarray) else value
    return out
