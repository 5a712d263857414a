"""The ball's evidence embedding: a recursive Bayesian estimate of (position, velocity).

Generalised filtering learns motion from the generalised coordinates of its data, y~ =
(y, y', y''), which DEM forms from a dense time series. Level 3's ball evidence is sparse
and irregular (level 2's sightings: about 20 per second, none while the ball is lost), so
its motion cannot be read off the samples; it is estimated here, by the exact Bayesian
update of a ballistic ball under the game's rules, and handed to the filter as the ball's
generalised sample y~ = (position, velocity), the covariance published beside it. That is
a filtering covariance: it remembers how long the ball went unseen and how many sightings
fixed it, which the filter's Laplace curvature of one instant cannot.

State m = [bx, by, bvx, bvy] (m, m/s), covariance P. The rules it knows (the game's, common
knowledge, from the physics config):

- flight: m(t + tau) = F m, F = [[I, tau I], [0, I]], P -> F P F' + Q(tau) with a random
  acceleration of intensity q: Q = q [[tau^3/3 I, tau^2/2 I], [tau^2/2 I, tau I]];
- walls: specular reflection at |by| = h (by mirrored, bvy negated), exact between steps;
- paddles: reflection at the paddle's face, bvx -> -e bvx, at the player's only when the
  sensed paddle covers the ball's y there, at the opponent's always (it is not sensed, and
  a miss ends the rally, which the scoreboard tells); each adds velocity variance, and a
  hit at a paddle's end edge (the ball's centre beyond the flat face, where the world
  deflects the ball) adds the corner variance by its probability: at the player's from
  where the felt paddle meets the believed ball, at the opponent's from its aim (it steers
  at the ball, meeting it at d ~ N(0, opponent_aim_sd^2), the opponent's aim noise);
- the serve: a new rally puts the ball at rest at the centre; the launch gives it the serve
  distribution's velocity moments (speed and angle uniform, toward the player);
- the goal: a ball believed past a goal line while the rally goes on was in
  fact returned (the scoreboard would have said otherwise): turned back, widened;
- a paddle's outcome: at either paddle's line the other outcome is followed beside (at the
  player's, returned or missed; at the opponent's, returned or deflected off its end along
  its face, at the odds of a hit at its end edge (the ball's centre beyond the face's end,
  :func:`end_share`; its aim's prior puts 10 % of its hits there): from where the
  opponent is believed (level 3's track of it) when known, else its aim's prior), the
  likelier the belief, the sightings and negative findings weighing the two until one is
  DECIDE_NATS likelier;
- a touch: when the player's paddle feels the ball (the scoreboard counts the hit), the ball
  is at the paddle's face within its reach, leaving; a belief elsewhere, or still coming
  in, is placed there (its speed kept, its velocity widened by the surprise spread); the
  miss followed beside is ruled out, and the ball deflected along the face is followed
  beside instead, at the odds of a hit at the paddle's end edge;
- surprise: a sighting beyond the chi-square gate of its prediction (an edge hit, a return
  faster than the rules foresee) is dropped once; a second in a row restarts the velocity
  from a wide prior (a change point);
- negative findings: a look at a box that did not see the ball (likelihood ratio r of the
  finding, ball in the box against elsewhere) cuts the belief there, moment-matched
  (:func:`moment_match_miss`); a look the belief cannot explain (it was sure the ball was
  there) first widens it, the velocity half kept, half started over; a look that misses
  after lost_reset_s without a sighting says the ball is nowhere the belief can reach: it
  starts over from the table's moments (anywhere between the paddles, any velocity; at most
  once per lost_reset_s), so level 2's looks, led by it, search the whole table;
- late sightings and findings: replayed at their own time through the kept steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.special import ndtr

from services.proprio import ballistics
from shared import world
from shared.config import PhysicsConfig

Array = np.ndarray

# Reflections resolved within one propagation (a ball crosses the table in about 1.5 s and
# a wall in about 0.9 s: two per 0.2 s horizon are already generous).
MAX_REFLECTIONS = 8
# Turns a predicted crossing may take (walls and the opponent's return): walls come every
# 2 h / |vy| s, so this covers |vy| up to 64 (2 h) / horizon (13 m/s over the default 7 s).
MAX_CROSSING_TURNS = 64
# Normal restitution of the world's contact, derived from its solref (world.contact_restitution).
RESTITUTION = world.RESTITUTION
# Position variance of the ball placed at the centre (m^2): it sits there exactly.
CENTRE_VAR = 1e-6
# A ball seen this far (m) past the opponent's line is still at the contact (MuJoCo's contact
# is compliant); beyond, it has flown on (the opponent missed).
CONTACT_M = 0.03
# A ball believed this far (m) past a goal line while the rally goes on was in
# fact returned (a point would have ended the rally): it is turned back, its belief widened
# by LOST_POSITION_SD and the surprise velocity.
LOST_MARGIN_M = 0.1
LOST_POSITION_SD = 0.15
# Predict steps kept for replaying a late sighting (0.1 s at 100 Hz: a sighting comes at most
# a frame (1/60 s) and a fixation's tail late).
REPLAY_STEPS = 10
TIME_EPS = 1e-9
# How long (s) the other outcome at a paddle is followed; the evidence (nats) that settles it.
ALTERNATIVE_S = 0.3
DECIDE_NATS = 3.0
# Quadrature points per uniform of the serve draw (speed, angle).
SERVE_NODES = 64
# A negative finding this unlikely under the belief (ln Z, nats; Z < 0.1: the belief put
# over 90 % of the ball in the box) means the belief is wrong: it is widened, then cut.
LOST_LOOK_NATS = math.log(0.1)
# The weight a belief shown wrong keeps on its old velocity (see BallEmbedding._lost).
LOST_KEEP = 0.5
# Unseen for this many of level 2's looks in play when a look misses it: the ball has gone
# where widening cannot follow (a deflection along a paddle's face, a return the rules did
# not foresee), and the belief starts over from the whole table (BallEmbedding._anywhere).
# In play level 2 sees the ball at most of its looks: ten missed in a row are a loss, not
# bad luck, whatever its rate (BallEmbedding's lost_reset_s = LOST_RESET_LOOKS / its rate).
LOST_RESET_LOOKS = 10
# A touch the player's paddle feels puts the ball at its face, leaving; a belief within this
# (m) of the face agrees with it (it is turned, if still coming in, and updated by where
# the touch was).
TOUCH_NEAR_M = 0.1
# An outcome less likely than this is not followed beside the belief.
MIN_OUTCOME_P = 1e-6
# Gauss-Legendre nodes over a box's x span for its Gaussian moments, and how far (sd) from
# the mean that span is cut (the mass beyond is below 1e-15).
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(32)
BOX_SPAN_SD = 8.0


@dataclass(frozen=True)
class Rules:
    """Where the ball turns: the wall line h, the paddle faces' x lines, the reach of the
    player's paddle about its centre (half length + ball radius), and the end of its flat
    face (its half length: a hit within it is specular, the contact being frictionless;
    beyond, the ball meets the end edge)."""

    wall_h: float
    player_line: float
    opponent_line: float
    reach: float
    end_reach: float
    goal_x: float
    # The spread (m/s) of each velocity component of a ball deflected off a paddle's end.
    deflected_sd: float
    player_returns: bool | None = None  # None: when the paddle covers the ball
    opponent_returns: bool = True  # the opponent is not sensed: assumed to return
    # Where the opponent's paddle meets the ball: d = by - oy ~ N(0, opponent_aim_sd^2)
    # (it steers at the ball, with an aim error); 0: always at its centre.
    opponent_aim_sd: float = 0.0
    # The outcome followed beside at the opponent's line: the ball deflected off its end,
    # along its face (see _deflected), rather than returned.
    opponent_deflects: bool = False

    @classmethod
    def of(cls, physics: PhysicsConfig) -> Rules:
        face = world.PADDLE_HALF_THICKNESS + world.BALL_RADIUS
        return cls(
            wall_h=world.BALL_HALF_Y,
            player_line=physics.player_x + face,
            opponent_line=physics.opponent_x - face,
            reach=world.PADDLE_HALF_LENGTH + world.BALL_RADIUS,
            end_reach=world.PADDLE_HALF_LENGTH,
            goal_x=physics.goal_x,
            deflected_sd=0.5 * (physics.serve_speed_min + physics.serve_speed_max) / math.sqrt(3),
        )

    @cached_property
    def vector(self) -> Array:
        """The rules as the kernels take them (ballistics.RULE_FIELDS; flags 0 / 1,
        player_returns -1 for "when the paddle covers the ball"), read-only."""
        values = [getattr(self, name) for name in ballistics.RULE_FIELDS]
        out = np.array([-1.0 if v is None else float(v) for v in values])
        out.flags.writeable = False
        return out


def serve_moments(physics: PhysicsConfig, serve: int) -> tuple[Array, Array]:
    """Mean (2,) and covariance (2, 2) of the launch velocity (vx, vy) of serve number
    ``serve``: v = s (d cos a, sin a), s ~ U[s_min, s_max], a ~ U[-a_max, a_max], d = -1
    toward the player; d = +-1 with equal weight for random serves, by the serve's parity
    for alternating ones (odd ones to the player). Midpoint quadrature, exact to 1e-4."""
    u = (np.arange(SERVE_NODES) + 0.5) / SERVE_NODES
    s = physics.serve_speed_min + u * (physics.serve_speed_max - physics.serve_speed_min)
    a = (2.0 * u - 1.0) * math.radians(physics.serve_angle_max_deg)
    S, A = np.meshgrid(s, a, indexing="ij")
    if physics.serve_toward == "random":
        dirs = (-1.0, 1.0)
    elif physics.serve_toward == "alternate":
        dirs = (-1.0,) if serve % 2 == 1 else (1.0,)
    else:
        dirs = (-1.0,)
    v = np.concatenate(
        [np.stack([d * S * np.cos(A), S * np.sin(A)], axis=-1).reshape(-1, 2) for d in dirs]
    )
    mean = v.mean(axis=0)
    dv = v - mean
    return mean, dv.T @ dv / len(v)


def _mirror(m: Array, P: Array, axis: int, line: float, damp: float) -> tuple[Array, Array]:
    """Reflect at the line x_axis = line: position mirrored, velocity -damp times itself."""
    return ballistics.mirror(_vector(m), _matrix(P), axis, float(line), float(damp))


def _vector(m: Array) -> Array:
    """m as the kernels take it: a writable float64 C-ordered copy, whatever it was (a
    read-only message array, a view, integers), so that every call meets the one
    compiled signature ballistics.warm made, never a new compilation mid-match."""
    return np.array(m, dtype=np.float64, order="C")


def _matrix(P: Array) -> Array:
    """P as the kernels take it (as _vector)."""
    return np.array(P, dtype=np.float64, order="C")


def corner_probability(m: Array, P: Array, rules: Rules, paddle_y: float) -> float:
    """p(end | covered) for a ball at the player's line: :func:`end_share` of the offset
    d = by - paddle_y ~ N(m_y - paddle_y, P_yy) (the paddle felt, so known)."""
    return end_share(m[1] - paddle_y, math.sqrt(max(P[1, 1], 1e-12)), rules)


def end_share(mu: float, s: float, rules: Rules) -> float:
    """p(end | covered): the share of hits at offset d ~ N(mu, s^2) whose ball centre lies
    beyond the face's end (|d| > e, e the paddle's half length), meeting its end edge:

        p = 1 - [Phi((e - mu)/s) - Phi((-e - mu)/s)] / [Phi((r - mu)/s) - Phi((-r - mu)/s)].

    Within e the ball meets the flat, frictionless face and leaves specularly; beyond, the
    end edge's normal turns toward y and the ball leaves deflected, some of it along the
    face."""
    return _share_beyond(mu, s, rules.end_reach, rules.reach)


def _share_beyond(mu: float, s: float, inner: float, reach: float) -> float:
    """p(|d| > inner | |d| <= reach) for d ~ N(mu, s^2)."""
    return ballistics.share_beyond(float(mu), float(s), float(inner), float(reach))


def propagate(
    m: Array,
    P: Array,
    tau: float,
    q: float,
    rules: Rules,
    paddle_y: float,
    hit_var: float,
    corner_var: float = 0.0,
) -> tuple[Array, Array, int, list[tuple[str, bool]]]:
    """tau seconds of the ball under the rules: flight between events, each reflection
    exact at its time (walls specular; paddles with restitution e and hit_var added to the
    velocity's variance, at the player's paddle also p_corner corner_var, p_corner from
    :func:`corner_probability`; at the opponent's under ``rules.opponent_deflects`` the
    ball deflected along its face, :func:`_deflected`). The events, first in time first:
    a wall always reflects; at the player's line the ball reflects when the paddle covers
    its y there (or as ``rules.player_returns`` says), at the opponent's as
    ``rules.opponent_returns`` says; a paddle line is an event either way, so the other
    outcome can be followed beside (see BallEmbedding). At most MAX_REFLECTIONS events.
    Returns (m, P, reflections, paddle events (side, reflected)); the arithmetic is
    :func:`services.proprio.ballistics.propagate`'s."""
    m, P, turns, _, sides, reflected = ballistics.propagate(
        _vector(m), _matrix(P), float(tau), float(q), rules.vector, float(paddle_y),
        float(hit_var), float(corner_var), RESTITUTION, CONTACT_M, MAX_REFLECTIONS,
    )  # fmt: skip
    pairs = zip(sides.tolist(), reflected.tolist(), strict=True)
    events = [(_SIDES[side], bool(r)) for side, r in pairs]
    return m, P, int(turns), events


# ballistics' side codes -> the names propagate's events carry.
_SIDES = {ballistics.PLAYER: "player", ballistics.OPPONENT: "opponent"}


def crossing_horizon(physics: PhysicsConfig) -> float:
    """How far ahead (s) a crossing is predicted: the slowest served approach there and
    back, 2 (x_o - x_p) / (s_min cos a_max), the longest a ball in play takes from the
    player's line to the opponent's and back at the serve's speeds (returns keep vx up to
    the restitution)."""
    rules = Rules.of(physics)
    vx = physics.serve_speed_min * math.cos(math.radians(physics.serve_angle_max_deg))
    return 2.0 * (rules.opponent_line - rules.player_line) / max(vx, 1e-3)


@dataclass(frozen=True)
class Crossing:
    """Where and when the ball is next predicted at the player's line: y ~ N(y, var) (m,
    m^2) of its centre there, dt (s) from now."""

    y: float
    var: float
    dt: float


def crossing(
    m: Array,
    P: Array,
    q: float,
    rules: Rules,
    hit_var: float,
    horizon: float,
    corner_var: float = 0.0,
) -> Crossing | None:
    """The ball's next arrival at the player's line x_p under the rules, with its
    uncertainty carried: the flight, the walls folded and a return by the opponent on the
    way (exact reflections at their times, as :func:`propagate`), stopped where x reaches
    x_p; the arrival's y-variance is P_yy there, the position's spread at the line's time
    (the spread of the time of arrival, var(x) / vx^2, moves y by vy per second of it:
    var(y_c) = P_yy - 2 (vy / vx) P_xy + (vy / vx)^2 P_xx). None when the ball is not
    predicted there within ``horizon`` (s; :func:`crossing_horizon`), e.g. at rest,
    crawling along a face, or missed by the opponent."""
    found, y, var, dt = ballistics.crossing(
        _vector(m), _matrix(P), float(q), rules.vector, float(hit_var), float(horizon),
        float(corner_var), RESTITUTION, CONTACT_M, MAX_CROSSING_TURNS,
    )  # fmt: skip
    return Crossing(float(y), float(var), float(dt)) if found else None


def _deflected(m: Array, P: Array, sd: float) -> tuple[Array, Array]:
    """The ball deflected off the end of a paddle, along its face: vx' ~ N(0, sd^2), vy' ~
    N(vy, P_vy + sd^2), vx' independent of the rest; sd = Rules.deflected_sd.

    The end edge is frictionless and the contact near-elastic, so the ball keeps about its
    speed s while the edge's normal turns it anywhere from along the face to back out: each
    component moves by up to s either way, taken as uniform over [-s, s] (sd s / sqrt(3)),
    s the serves' mean speed. A ball deflected at vx about 0 crawls along the face,
    zigzagging between the walls, for seconds."""
    return ballistics.deflected(_vector(m), _matrix(P), float(sd))


def _kalman(m: Array, P: Array, z: Array, R: Array) -> tuple[Array, Array]:
    """The update by a position sighting z (covariance R), H = [I, 0]: K = P H' S^-1,
    S = H P H' + R; m + K (z - H m), (I - K H) P (I - K H)' + K R K'
    (:func:`services.proprio.ballistics.kalman`)."""
    return ballistics.kalman(_vector(m), _matrix(P), _vector(z), _matrix(R))


def _neg_log_lik(z: Array, R: Array, m: Array, P: Array) -> float:
    """-ln N(z; H m, H P H' + R) up to a constant: 1/2 (nu' S^-1 nu + ln det S)."""
    d2, log_det = ballistics.innovation(_vector(m), _matrix(P), _vector(z), _matrix(R))
    return 0.5 * (d2 + log_det)


def box_moments(mu: Array, S: Array, lo: Array, hi: Array) -> tuple[float, Array, Array]:
    """w = P(lo <= b <= hi) for b ~ N(mu, S) in 2-D, and b's mean (2,) and covariance (2, 2)
    given that it lies in the box (mu, S themselves when w is 0).

    Exact in y given x: y | x ~ N(a(x), s^2), a = mu_y + (S_xy / S_xx)(x - mu_x), s^2 =
    S_yy - S_xy^2 / S_xx, whose mass and first two moments over [y0, y1] are closed-form
    (alpha, beta the standardised ends: Z = Phi(beta) - Phi(alpha), M1 = a Z + s (phi(alpha) -
    phi(beta)), M2 = (a^2 + s^2) Z + 2 a s (phi(alpha) - phi(beta)) + s^2 (alpha phi(alpha) -
    beta phi(beta))); x is integrated by Gauss-Legendre over the box's span within
    BOX_SPAN_SD of mu_x.
    """
    sx = math.sqrt(max(float(S[0, 0]), 1e-18))
    x0 = max(float(lo[0]), float(mu[0]) - BOX_SPAN_SD * sx)
    x1 = min(float(hi[0]), float(mu[0]) + BOX_SPAN_SD * sx)
    if x1 <= x0:
        return 0.0, np.asarray(mu, dtype=float), np.asarray(S, dtype=float)
    x = 0.5 * (x1 - x0) * _GL_NODES + 0.5 * (x1 + x0)
    gx = (
        0.5
        * (x1 - x0)
        * _GL_WEIGHTS
        * np.exp(-0.5 * ((x - mu[0]) / sx) ** 2)
        / (sx * math.sqrt(2.0 * math.pi))
    )
    slope = float(S[0, 1]) / sx**2
    s = math.sqrt(max(float(S[1, 1]) - slope * float(S[0, 1]), 1e-18))
    a = mu[1] + slope * (x - mu[0])
    alpha, beta = (lo[1] - a) / s, (hi[1] - a) / s
    phi_a, phi_b = _phi(alpha), _phi(beta)
    M0 = ndtr(beta) - ndtr(alpha)
    M1 = a * M0 + s * (phi_a - phi_b)
    M2 = (a**2 + s**2) * M0 + 2.0 * a * s * (phi_a - phi_b) + s**2 * (alpha * phi_a - beta * phi_b)
    w = float(gx @ M0)
    if not w > 1e-300:
        return 0.0, np.asarray(mu, dtype=float), np.asarray(S, dtype=float)
    mean = np.array([gx @ (x * M0), gx @ M1]) / w
    xx, xy, yy = gx @ (x * x * M0) / w, gx @ (x * M1) / w, gx @ M2 / w
    cov = np.array([[xx, xy], [xy, yy]]) - np.outer(mean, mean)
    return min(w, 1.0), mean, cov


def _phi(u: Array) -> Array:
    return np.exp(-0.5 * u**2) / math.sqrt(2.0 * math.pi)


def moment_match_miss(
    m: Array, P: Array, lo: Array, hi: Array, ratio: float
) -> tuple[Array, Array, float]:
    """(m', P', ln Z): the state after a negative finding at the box (see BallEmbedding.miss).
    Unchanged (ln Z = 0) when the box holds none of the belief."""
    mu, S = m[:2], P[:2, :2]
    w, mu_in, S_in = box_moments(mu, S, lo, hi)
    cut = (1.0 - ratio) * w
    Z = 1.0 - cut
    if cut <= 0.0:
        return m, P, 0.0
    # Centred on mu, so the subtraction below loses no digits to mu mu'.
    d_in = mu_in - mu
    shift = -cut * d_in / Z
    S_new = (S - cut * (S_in + np.outer(d_in, d_in))) / Z - np.outer(shift, shift)
    G = P[:, :2] @ np.linalg.inv(S)
    P_new = P - G @ (S - 0.5 * (S_new + S_new.T)) @ G.T
    return m + G @ shift, 0.5 * (P_new + P_new.T), math.log(Z)


class BallEmbedding:
    """The ball's (position, velocity) from sparse sightings under the game's rules."""

    def __init__(
        self,
        physics: PhysicsConfig,
        q: float = 1.0,
        gate: float = 13.8,
        change_sd: float = 1.0,
        hit_sd: float = 0.2,
        corner_sd: float = 0.0,
        opponent_aim_sd: float = 0.0,
        look_rate_hz: float = 25.0,
    ) -> None:
        """q: random acceleration (m^2/s^3); gate: chi^2 (2 dof) beyond which a sighting is
        a surprise (13.8: p = 0.001); change_sd: the velocity's standard deviation after a
        surprise (m/s); hit_sd: velocity noise a paddle reflection adds (m/s); corner_sd:
        what a hit near the end of either paddle adds (m/s), at the opponent's by the share
        of its hits there, d ~ N(0, opponent_aim_sd^2) (m); look_rate_hz: level 2's looks
        per second (sensory.mdp_rate_hz), which sets how long unseen is lost
        (LOST_RESET_LOOKS of them).

        The touch's x spread: a felt touch comes with the first state after the contact,
        within a state period 1 / state_rate_hz, in which the ball moves at most the
        fastest serve's speed plus the paddle's (a moving paddle's end can add its speed)."""
        self.physics = physics
        self.rules = replace(Rules.of(physics), opponent_aim_sd=opponent_aim_sd)
        self.q, self.gate = q, gate
        self.change_var, self.hit_var, self.corner_var = change_sd**2, hit_sd**2, corner_sd**2
        self.horizon = crossing_horizon(physics)
        self.lost_reset_s = LOST_RESET_LOOKS / look_rate_hz
        self.touch_x_sd = (physics.serve_speed_max + physics.paddle_speed) / physics.state_rate_hz
        self.t: float | None = None
        self.resting = False  # at the centre before the serve: known exactly, nothing to learn
        self.m = np.zeros(4)
        self.P = np.diag([CENTRE_VAR, CENTRE_VAR, CENTRE_VAR, CENTRE_VAR])
        self.sightings = self.surprises = self.reflections = self.rallies = 0
        self.strikes = 0  # surprising sightings in a row
        self.losses = 0  # beliefs that passed the goal line during a rally
        self.alternatives = 0  # sightings that chose the other outcome at a paddle
        self.misses = 0  # negative findings fused
        self.touches = 0  # hits the player's paddle felt
        self.touch_placements = 0  # of them, ones that placed a belief that was elsewhere
        self.lost_looks = 0  # of them, ones the belief could not explain (it was widened)
        self.searches = 0  # looks that missed after lost_reset_s unseen: started over (table)
        self.seen_t = -math.inf  # when a sighting was last fused (or the ball put by the rules)
        self.searched_t = -math.inf  # when the belief last started over from the whole table
        # The other outcome at the last paddle line: (m, P, its rules, its age in s, its
        # log odds against the belief).
        self.alt: tuple[Array, Array, Rules, float, float] | None = None  # + log odds
        self.phase_t = -math.inf  # when the ball was last put at rest or launched
        self.touch: tuple[float, float] | None = None  # (t, paddle y) of the newest touch
        # Where the opponent's paddle is believed (y, variance: level 3's track of it), for
        # where it meets the ball; None: only its aim's prior.
        self.opponent: tuple[float, float] | None = None
        self.stale = 0  # sightings from before that, dropped
        # (t, paddle_y, state before) of the newest predict steps, for late sightings.
        self._history: list[tuple[float, float, tuple]] = []

    # -- the rules of a rally ---------------------------------------------------------------
    def rest_at_centre(self, t: float) -> None:
        """A new rally: the ball at rest at the centre."""
        self.t, self.m = t, np.zeros(4)
        self.P = np.diag([CENTRE_VAR, CENTRE_VAR, CENTRE_VAR, CENTRE_VAR])
        self.resting = True
        self.alt = None
        self._history = []  # nothing before the rally is replayed into it
        self.phase_t = self.seen_t = t
        self.rallies += 1

    def launch(self, t: float, serve: int) -> None:
        """The serve: the ball leaves the centre with the serve distribution's velocity."""
        mean, cov = serve_moments(self.physics, serve)
        self.t, self.resting, self.alt = t, False, None
        self._history = []  # a sighting of the ball at rest says nothing of its flight
        self.phase_t = self.seen_t = t
        self.m = np.array([0.0, 0.0, *mean])
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = np.eye(2) * CENTRE_VAR
        self.P[2:, 2:] = cov

    def felt_touch(self, t: float, paddle_y: float) -> bool:
        """The player's paddle felt the ball at t: it is at the face x = player_line, its y
        within reach r of the paddle's centre (uniform: N(paddle_y, r^2 / 3)), leaving (vx >
        0). The touch settles what was followed beside the belief (the miss, at this
        paddle: a ball felt was met, and a miss kept beside it could take over on a look
        that merely missed the ball, leaving the belief behind the paddle). A belief
        within TOUCH_NEAR_M of the face agrees: turned if still coming in (vx -> -e vx; a
        contact is felt from its first millisecond), then updated by that position. Any
        other (the ball lost and believed elsewhere) is placed there: vx = e |vx| and vy
        kept, each widened by the surprise variance, the replay history dropped (nothing
        before the touch can undo it). Either way a touch at the paddle's end edge may have
        left the ball crawling along the face (:meth:`_deflection_beside`). Returns whether
        the belief was placed anew."""
        if self.resting or self.t is None or not math.isfinite(paddle_y):
            return False
        self.touches += 1
        self.predict(t, paddle_y)
        self.touch = (t, paddle_y)
        placed = self._touched(t, paddle_y)
        self.touch_placements += int(placed)
        return placed

    def _touched(self, t: float, paddle_y: float) -> bool:
        """The touch's effect on the belief at t (see felt_touch; replayed by _at when a late
        finding goes back past it)."""
        self.alt = None
        line = self.rules.player_line
        z = np.array([line, paddle_y])
        R = np.diag([self.touch_x_sd**2, self.rules.reach**2 / 3.0])
        if abs(self.m[0] - line) < TOUCH_NEAR_M:
            p_end = self._player_end_share(paddle_y)  # where the belief met the paddle
            if self.m[2] < 0:  # felt before the belief reached the face: it turns here
                self.m[2] *= -RESTITUTION
                self.P[2, :] *= -RESTITUTION
                self.P[:, 2] *= -RESTITUTION
            self.m, self.P = _kalman(self.m, self.P, z, R)
            self._deflection_beside(p_end)
            return False
        vx, vy, vy_var = RESTITUTION * abs(self.m[2]), self.m[3], self.P[3, 3]
        self.m = np.array([line, paddle_y, vx, vy])
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = R
        self.P[2, 2] = self.change_var
        self.P[3, 3] = vy_var + self.change_var
        self._history, self.strikes = [], 0
        self.seen_t = t
        self._deflection_beside(self._player_end_share(paddle_y))
        return True

    def _player_end_share(self, paddle_y: float) -> float:
        """p(end) of a touch: :func:`end_share` of d = by - paddle_y ~ N(m_y - paddle_y,
        P_yy) (the paddle felt, so known)."""
        mu, s = float(self.m[1]) - paddle_y, math.sqrt(max(self.P[1, 1], 1e-12))
        return end_share(mu, s, self.rules)

    def _deflection_beside(self, p: float) -> None:
        """After a touch with probability p of a hit at the paddle's end edge: the ball
        deflected along the face (:func:`_deflected`, as at the opponent's) followed beside
        the return at odds p / (1 - p), the likelier of the two the belief. A ball off the
        paddle's very end may crawl along its face for seconds, where looks that follow the
        return's path would not find it. The odds are the end edge's (the ball's centre
        beyond the face's end), so a touch within the flat face, which returns the ball
        specularly, leaves the return the belief."""
        if not p > MIN_OUTCOME_P or self.rules.opponent_aim_sd <= 0.0:
            return  # ruled out, or not modelled (opponent_aim_sd 0: the plain rules)
        p = min(p, 1.0 - MIN_OUTCOME_P)
        dm, dP = _deflected(self.m, self.P, self.rules.deflected_sd)
        log_odds = math.log(p / (1.0 - p))
        if log_odds > 0.0:
            self.m, self.P, dm, dP = dm, dP, self.m, self.P
            log_odds = -log_odds
        self.alt = (dm, dP, self.rules, 0.0, log_odds)

    # -- filtering --------------------------------------------------------------------------
    def predict(self, t: float, paddle_y: float) -> None:
        """Advance the estimate to sim time t (the player's paddle at paddle_y); the state
        before the step is kept (REPLAY_STEPS of them) so a late sighting can be replayed."""
        self._record(t, paddle_y)
        if self.t is None or self.resting:
            self.t = t
            return
        tau = t - self.t
        if tau > 0:
            y = paddle_y if math.isfinite(paddle_y) else math.inf
            m0, P0 = self.m, self.P
            self.m, self.P, turns, events = propagate(
                m0, P0, tau, self.q, self.rules, y, self.hit_var, self.corner_var
            )
            self.reflections += turns
            self.t = t
            self._follow_alternative(m0, P0, tau, y, events)
            if abs(self.m[0]) > self.rules.goal_x + LOST_MARGIN_M:
                self._returned_after_all()

    def _record(self, t: float, paddle_y: float) -> None:
        self._history.append((t, paddle_y, self._snapshot()))
        del self._history[:-REPLAY_STEPS]

    def _snapshot(self) -> tuple:
        # The counters a step may move go back too, so a replayed step counts once.
        counts = (self.reflections, self.losses, self.alternatives)
        return (self.t, self.m, self.P, self.alt, self.resting, self.strikes, counts)

    def _restore(self, snap: tuple) -> None:
        self.t, self.m, self.P, self.alt, self.resting, self.strikes, counts = snap
        self.reflections, self.losses, self.alternatives = counts

    def _follow_alternative(
        self, m0: Array, P0: Array, tau: float, paddle_y: float, events: list
    ) -> None:
        """At a paddle's line the belief took one outcome (returned or missed); the other
        is followed beside it, both updated by the sightings, until their evidence tells
        them apart (see _weigh) or ALTERNATIVE_S runs out (the likelier one stays)."""
        if self.alt is not None:
            am, aP, rules, age, log_odds = self.alt
            am, aP, _, _ = propagate(
                am, aP, tau, self.q, rules, paddle_y, self.hit_var, self.corner_var
            )
            self.alt = (am, aP, rules, age + tau, log_odds)
            if age + tau >= ALTERNATIVE_S:
                self._settle(log_odds > 0.0)
        elif events:
            side, reflected = events[0]
            log_odds = 0.0
            if side == "player":
                rules = replace(self.rules, player_returns=not reflected)
            elif reflected and self.rules.opponent_aim_sd > 0.0:
                # Returned, or deflected off its end, at the odds of a hit there (a miss the
                # scoreboard tells within a tenth of a second).
                rules = replace(self.rules, opponent_deflects=True)
                p = self._opponent_end_share()
                log_odds = math.log(max(p, 1e-12) / max(1.0 - p, 1e-12))
            else:
                rules = replace(self.rules, opponent_returns=not reflected)
            am, aP, _, _ = propagate(
                m0, P0, tau, self.q, rules, paddle_y, self.hit_var, self.corner_var
            )
            if log_odds > 0.0:
                # The other outcome is the likelier: it becomes the belief (which level 2's
                # predictions follow), the plain return the one followed beside.
                self.m, self.P, am, aP = am, aP, self.m, self.P
                rules, log_odds = self.rules, -log_odds
            self.alt = (am, aP, rules, 0.0, log_odds)

    def _opponent_end_share(self) -> float:
        """p(end) of the opponent's hit: :func:`end_share` of d = by - oy at its line,
        d ~ N(by - oy, P_yy + var(oy)) from the opponent's believed place when it is known
        more closely than its aim, else N(0, opponent_aim_sd^2) (it steers at the ball)."""
        aim_sd = self.rules.opponent_aim_sd
        if self.opponent is not None and self.opponent[1] < aim_sd**2:
            oy, var = self.opponent
            s = math.sqrt(max(self.P[1, 1] + var, 1e-12))
            return end_share(float(self.m[1]) - oy, s, self.rules)
        return end_share(0.0, aim_sd, self.rules)

    def _weigh(self, z: Array, R: Array) -> bool:
        """A sighting's evidence between the outcomes: log odds of the other one grow by
        ln N(z; alt) - ln N(z; belief); each is updated by it; beyond DECIDE_NATS either
        way the question is settled. Returns whether the other outcome took over."""
        am, aP, rules, age, log_odds = self.alt
        log_odds += _neg_log_lik(z, R, self.m, self.P) - _neg_log_lik(z, R, am, aP)
        am, aP = _kalman(am, aP, z, R)
        self.alt = (am, aP, rules, age, log_odds)
        if abs(log_odds) > DECIDE_NATS:
            self._settle(log_odds > 0.0)
            return log_odds > 0.0
        return False

    def _settle(self, take_other: bool) -> None:
        if take_other:
            self.m, self.P = self.alt[0], self.alt[1]
            self.alternatives += 1
            self.strikes = 0
        self.alt = None

    def _returned_after_all(self) -> None:
        """The belief passed a goal line, yet the rally goes on: the ball was returned
        after all. Mirror it back over that paddle's line, and widen it."""
        r = self.rules
        line = r.player_line if self.m[0] < 0 else r.opponent_line
        self.m, self.P = _mirror(self.m, self.P, 0, line, RESTITUTION)
        self.P[:2, :2] += np.eye(2) * LOST_POSITION_SD**2
        self.P[2:, 2:] += np.eye(2) * self.change_var
        self.losses += 1

    def update(self, z: Array, R: Array, t_obs: float) -> bool:
        """Fuse a position sighting z (2,) with covariance R (2, 2) taken at t_obs <= t.

        Kalman at t_obs: K = P H' S^-1, S = H P H' + R, H = [I, 0]; m += K (z - H m);
        P = (I - K H) P (I - K H)' + K R K'. With the other outcome at a paddle still
        followed, the sighting first weighs the two. A sighting with d^2 = nu' S^-1 nu
        above the gate is a surprise: the first is dropped as an outlier; a second in a
        row is a change point, which widens P's velocity block before the update (and adds
        nu nu' to its position's). Late sightings: see _at. Returns whether it was a
        surprise.
        """
        z, R = np.asarray(z, dtype=float), np.asarray(R, dtype=float)
        if z.shape != (2,) or not np.isfinite(z).all() or not np.isfinite(R).all():
            return False
        return bool(self._at(t_obs, lambda: self._fuse(z, R)))

    def miss(self, lo: Array, hi: Array, ratio: float, t_obs: float) -> float:
        """Fuse a negative finding: a look at the box lo <= (bx, by) <= hi at t_obs that
        did not see the ball, ratio = p(finding | ball in box) / p(finding | elsewhere).

        The likelihood l(b) = 1 - (1 - ratio) 1_box(b) times N(b; mu, S) (the position's
        marginal) is moment-matched: with w = P(b in box), (mu_in, S_in) the moments inside
        it (:func:`box_moments`) and Z = 1 - (1 - ratio) w,

            mu' = (mu - (1 - ratio) w mu_in) / Z,
            S' = (S + mu mu' - (1 - ratio) w (S_in + mu_in mu_in')) / Z - mu' mu'^T;

        the velocity follows by the regression the prior holds (p(v | b) is untouched by a
        likelihood on b): m += G (mu' - mu), P -= G (S - S') G', G = P[:, :2] S^-1. Nothing
        is learnt while the ball rests (the rules place it). Returns ln Z, the finding's
        log evidence (0: it said nothing; very negative: the belief was sure the ball was
        there).
        """
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if (
            lo.shape != (2,)
            or hi.shape != (2,)
            or not (np.isfinite(lo).all() and np.isfinite(hi).all())
            or not (hi > lo).all()
            or not 0.0 <= ratio < 1.0
        ):
            return 0.0
        return float(self._at(t_obs, lambda: self._fuse_miss(lo, hi, ratio), default=0.0))

    def _at(self, t_obs: float, fuse, default=False):
        """Run fuse() with the estimate at t_obs <= t, and return what it returns.

        A late finding is fused where it belongs: the estimate goes back to the newest kept
        state at or before t_obs, advances to t_obs, takes the finding, and replays the
        steps since (so a bounce in between is crossed by the rules, not by a straight
        line); one from before the ball was last put at rest or served is dropped (and
        ``default`` returned).
        """
        if t_obs < self.phase_t - TIME_EPS:  # of the ball before it was put at rest or served
            self.stale += 1
            return default
        if self.t is not None and t_obs < self.t - TIME_EPS:
            kept = [
                i
                for i, (_, _, snap) in enumerate(self._history)
                if snap[0] is not None and snap[0] <= t_obs + TIME_EPS
            ]
            if kept:
                i = kept[-1]
                replay = self._history[i:]
                self._history = self._history[:i]
                self._restore(replay[0][2])
                # A touch felt in the replayed span is felt again, where it falls.
                touch = self.touch if self.touch and self.touch[0] > self.t + TIME_EPS else None
                self.predict(t_obs, replay[0][1])
                if touch is not None and touch[0] <= t_obs + TIME_EPS:
                    self._touched(*touch)
                    touch = None
                result = fuse()
                for t_step, paddle_y, _ in replay:
                    self.predict(t_step, paddle_y)
                    if touch is not None and t_step >= touch[0] - TIME_EPS:
                        self._touched(*touch)
                        touch = None
                return result
        return fuse()

    def _fuse_miss(self, lo: Array, hi: Array, ratio: float) -> float:
        """The negative finding taken now (see miss). One the belief cannot explain (ln Z
        below LOST_LOOK_NATS: it was sure the ball was in the box) says the belief is
        wrong, not merely unlucky: it is widened first (_lost), then cut. With the other
        outcome at a paddle still followed, the finding weighs the two as a sighting does
        (by their ln Z)."""
        if self.resting:
            return 0.0
        if self.t - max(self.seen_t, self.searched_t) > self.lost_reset_s:
            # Looks have missed the ball for that long: it is nowhere the belief reaches.
            self.searches += 1
            self.searched_t, self.alt = self.t, None
            m, P, ln_z = moment_match_miss(*self._anywhere(), lo, hi, ratio)
        else:
            m, P, ln_z = moment_match_miss(self.m, self.P, lo, hi, ratio)
        if ln_z < LOST_LOOK_NATS:
            self.lost_looks += 1
            m, P, _ = moment_match_miss(*self._lost(hi - lo), lo, hi, ratio)
        self.m, self.P = m, P
        if self.alt is not None:
            am, aP, rules, age, log_odds = self.alt
            am, aP, ln_z_alt = moment_match_miss(am, aP, lo, hi, ratio)
            log_odds += ln_z_alt - ln_z
            self.alt = (am, aP, rules, age, log_odds)
            if abs(log_odds) > DECIDE_NATS:
                self._settle(log_odds > 0.0)
        self.misses += 1
        return ln_z

    def _lost(self, extent: Array) -> tuple[Array, Array]:
        """The belief once a look has shown it wrong: the ball kept its velocity (weight
        LOST_KEEP) or it has done something unforeseen, a velocity N(0, change_var I)
        (weight 1 - LOST_KEEP), moment-matched: mean rho v, covariance rho P_v + (1 - rho)
        change_var I + rho (1 - rho) v v'; the position widened by the look's half extent.
        Keeping the old velocity whole would carry the belief on along the wrong path at
        full speed while the looks search around it."""
        rho, v = LOST_KEEP, self.m[2:]
        m, P = self.m.copy(), self.P.copy()
        m[2:] = rho * v
        P[2:, 2:] = (
            rho * self.P[2:, 2:]
            + (1.0 - rho) * self.change_var * np.eye(2)
            + rho * (1.0 - rho) * np.outer(v, v)
        )
        P[:2, 2:] *= rho
        P[2:, :2] *= rho
        P[:2, :2] += np.diag((extent / 2) ** 2)
        return m, P

    def _anywhere(self) -> tuple[Array, Array]:
        """The belief of a ball that could be anywhere in play: the moments of a uniform
        position over the play area (:func:`shared.world.play_area`: mean at its centre,
        variance width^2 / 12 per axis) and a velocity N(0, change_var I)."""
        lo, hi = world.play_area(self.physics)
        m = np.zeros(4)
        m[:2] = 0.5 * (lo + hi)
        P = np.diag([*((hi - lo) ** 2 / 12.0), self.change_var, self.change_var])
        return m, P

    def _fuse(self, z: Array, R: Array) -> bool:
        """The Kalman update of a sighting taken now (see update)."""
        if self.resting:  # where a resting ball is, the rules already say
            return False
        if self.alt is not None and self._weigh(z, R):
            self.sightings += 1  # settled for the other outcome, which took it already
            return False
        d2, _ = ballistics.innovation(_vector(self.m), _matrix(self.P), _vector(z), _matrix(R))
        surprise = d2 > self.gate
        if surprise:
            self.surprises += 1
            self.strikes += 1
            if self.strikes < 2:  # one surprise is an outlier (a spoiled sighting): dropped
                return True
            # A second in a row: the ball did do something unforeseen (a change point).
            # Its position is as much in doubt as the sighting's miss says (nu nu').
            P = np.zeros((4, 4))
            nu = z - self.m[:2]
            P[:2, :2] = self.P[:2, :2] + R + np.outer(nu, nu)
            P[2:, 2:] = np.eye(2) * self.change_var
            self.P = P
        self.strikes = 0
        self.m, self.P = _kalman(self.m, self.P, z, R)
        self.sightings += 1
        self.seen_t = max(self.seen_t, self.t)
        return surprise

    def crossing(self) -> Crossing | None:
        """The belief's next arrival at the player's line (:func:`crossing`); None while the
        ball rests, or when it is not predicted there (see :func:`crossing`)."""
        if self.resting or self.t is None:
            return None
        return crossing(
            self.m, self.P, self.q, self.rules, self.hit_var, self.horizon, self.corner_var
        )

    def ahead(self, horizons: Array, paddle_y: float) -> tuple[Array, Array]:
        """Ball position moments tau ahead for each horizon, each :func:`propagate` from the
        estimate: (k, 2) means, (k, 2, 2) covs."""
        y = float(paddle_y) if math.isfinite(paddle_y) else math.inf
        # As floats, whatever the config gave: one compiled signature, the warmed one.
        q, hit_var, corner_var = float(self.q), float(self.hit_var), float(self.corner_var)
        return ballistics.ahead(
            _vector(self.m), _matrix(self.P), _vector(horizons), q, self.rules.vector, y,
            hit_var, corner_var, RESTITUTION, CONTACT_M, MAX_REFLECTIONS,
        )  # fmt: skip
