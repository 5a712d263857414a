"""Level 4's generative model: the game as a discrete decision (DESIGN.md "Level 4 — intero").

Hidden factors, one step lasting dt = 1 / rate_hz:

- s, the coarse ball state (ix, iy, ih), flat index s = (ix ny + iy) nh + ih: nx bins along
  x from the player's contact line to the opponent's, ny bins across the ball's band
  |y| <= h, and nh sectors of its direction of motion (sector k centred on the angle
  (k + 1/2) 2 pi / nh from +x, so no sector straddles vx = 0). Not controlled. Its
  transitions B_s = E[Dir(b)] are learned: the counts b start from the game's rules (a
  ballistic ball reflected by the walls and returned at both paddle lines, sampled over
  each state; :func:`rules_transitions`) or flat (naive), and play adds to them. It tells
  *when* the ball meets the player's line;
- c, the crossing bin: where the ball will next cross the player's line (nc = np bins, the
  paddle bins' centres with edges midway between them and the outer ones at the ball's
  band, |y| <= h). Not controlled. Between paddle lines a ballistic ball's crossing is a
  constant of its flight (walls fold it, they do not move it); it changes where a paddle
  meets the ball. So B_c = (1 - eps) I + eps / nc, eps = min(1, v dt / L) the chance that a
  ball at the serves' mean speed v meets one of the paddle lines, L apart, within a step
  (:func:`crossing_transitions`). It tells *where*;
- p, the paddle's bin (np bins across its travel), controlled: under action u (the target
  bin) the paddle moves toward u by its speed limit, paddle_speed dt, at most
  (:func:`paddle_transitions`; the body is known, not learned).

Outcomes:

- o_ball, the coarse ball state, A = I: level 3's Gaussian belief over (bx, by, bvx, bvy)
  becomes a soft outcome by Bayesian model reduction against each state's reduced prior
  (:func:`discretise`);
- o_crossing, the crossing bin, A = I: level 3's prediction of the crossing N(y_c, var_c)
  (walls folded, its uncertainty carried) by model reduction against each bin
  (:func:`discretise_crossing`); flat when level 3 predicts none;
- o_paddle, the paddle's bin, A = I, from level 3's paddle belief likewise;
- o_intero in {nothing, hit, miss} (from the scoreboard's events) of a step, from the ball
  and crossing at its start and the paddle at its end (where the step's action took the
  paddle that met the ball: :func:`arrival_clock`), A[o, s, c, p] = E[Dir(a)]
  with one Dirichlet per tied cell k = (arrives(s), c - p): whether a ball in s meets the
  player's line soon (ix = 0, heading to the player) and the offset of the paddle's bin
  from the crossing's. The tie is the game's symmetry: a paddle face hits what comes within
  its reach of its centre wherever along the line it stands, so what matters is where the
  ball crosses relative to the paddle, not where either is (2 (2 np - 1) cells, learned
  from a few dozen contacts; nx ny nh nc np would need thousands). The rules' prior: a ball
  arriving meets the line within the step with probability |vx| dt / wx (averaged over the
  arriving states), and is hit when the paddle in bin p covers it (the fraction of the
  crossing bin within reach of the paddle bin's centre, averaged over the bins of each
  offset).

The mirror y -> -y ties what is learned a second time. The walls, the paddle lines, the
paddles' faces, the serves (angles drawn within +-serve_angle_max_deg) and the opponent (it
follows the ball, whatever its side) are symmetric about y = 0 in every world the
configuration can make, so a ball mirrored behaves as the ball mirrored: the hit cell of
offset -k is the cell of k (the paddle below the crossing as far as it was above), and the
ball's transition from m(s) to m(s') is the one from s to s' (:meth:`Bins.mirror_states`).
:meth:`Counts.learn` adds each step's share to a pair and to its mirror, so the two stay
one Dirichlet (equal counts, from a symmetric start) and a contact or a flight teaches both
sides of the table.

Preferences C over o_intero: ln C(hit) = hit_nats, ln C(miss) = -miss_nats (normalised).
Policies hold one target bin for the horizon (np of them, not np ** horizon). o_ball,
o_crossing and o_paddle are exact and carry no preference: their information gain is the
entropy of states no policy is chosen to learn about (under A = I it would reward a paddle
whose bin is unpredictable), so G is taken over o_intero alone.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse

from shared import world
from shared.aif import discrete as dm
from shared.aif.link import (
    bmr_scalar,
    posterior_over_states,
    softmax,
)
from shared.config import InteroConfig, PhysicsConfig

Array = np.ndarray

NOTHING, HIT, MISS = range(3)
OUTCOMES = ("nothing", "hit", "miss")
# Probability floor of an outcome the rules call impossible (nothing is).
OUTCOME_FLOOR = 1e-3
# Level 3's belief is read as obtained under this broad full prior (BMR needs one):
# N(0, diag(sd^2)) over (bx, by, bvx, bvy), far wider than the table and the speeds.
FULL_PRIOR_SD = np.array([10.0, 10.0, 20.0, 20.0])
PADDLE_PRIOR_SD = 10.0


@dataclass(frozen=True)
class Bins:
    """The coarse grid in world metres: ball x and y bin edges, heading sectors, the
    typical speed that places each heading's reduced prior, the paddle bins' centres
    (evenly spaced from stop to stop; a bin's width is their spacing)."""

    x_edges: Array
    y_edges: Array
    headings: int
    speed: float
    paddle_y: Array
    dt: float
    line_gap: float  # L: the distance between the two paddle lines (m)

    @classmethod
    def of(cls, physics: PhysicsConfig, intero: InteroConfig) -> Bins:
        face = world.PADDLE_HALF_THICKNESS + world.BALL_RADIUS
        x_lo, x_hi = physics.player_x + face, physics.opponent_x - face
        h, travel = world.BALL_HALF_Y, world.PADDLE_HALF_Y
        return cls(
            x_edges=np.linspace(x_lo, x_hi, intero.x_bins + 1),
            y_edges=np.linspace(-h, h, intero.y_bins + 1),
            headings=intero.headings,
            speed=0.5 * (physics.serve_speed_min + physics.serve_speed_max),
            # The end bins sit at the travel's stops: a ball crossing by a wall is reached
            # only from there (half a bin inside, the paddle would miss it by millimetres).
            paddle_y=np.linspace(-travel, travel, intero.paddle_bins),
            dt=1.0 / intero.rate_hz,
            line_gap=x_hi - x_lo,
        )

    @property
    def nx(self) -> int:
        return len(self.x_edges) - 1

    @property
    def ny(self) -> int:
        return len(self.y_edges) - 1

    @property
    def n_states(self) -> int:
        return self.nx * self.ny * self.headings

    @property
    def n_paddle(self) -> int:
        return len(self.paddle_y)

    @property
    def paddle_width(self) -> float:
        return float(self.paddle_y[1] - self.paddle_y[0]) if self.n_paddle > 1 else 1.0

    @property
    def n_crossing(self) -> int:
        return self.n_paddle

    @property
    def crossing_edges(self) -> Array:
        """Edges of the crossing bins: midway between the paddle bins' centres, the outer
        ones at the ball's band |y| <= h (a crossing beyond the travel is met from its stop)."""
        mid = 0.5 * (self.paddle_y[:-1] + self.paddle_y[1:])
        h = float(self.y_edges[-1])
        return np.concatenate([[-h], mid, [h]])

    @property
    def n_offsets(self) -> int:
        """Offsets c - p of a crossing bin from a paddle bin: -(np - 1) .. np - 1."""
        return 2 * self.n_paddle - 1

    @property
    def n_hit_cells(self) -> int:
        return 2 * self.n_offsets

    def arrives(self, s: Array) -> Array:
        """Whether a ball in state s meets the player's line soon: in the first x-bin,
        heading to the player (the sector's centre decides the sign of vx; none straddles
        vx = 0)."""
        ix, _, ih = self.unravel(s)
        return (np.asarray(ix) == 0) & (np.cos(self.heading_angles()[ih]) < 0)

    @functools.cached_property
    def arriving(self) -> Array:
        """(n,) bool: :meth:`arrives` of every state, computed once (read-only)."""
        out = self.arrives(np.arange(self.n_states))
        out.flags.writeable = False
        return out

    def offsets(self) -> Array:
        """(nc, np): c - p + np - 1, the tied offset index of each crossing and paddle bin."""
        c, p = np.arange(self.n_crossing)[:, None], np.arange(self.n_paddle)[None, :]
        return c - p + self.n_paddle - 1

    def hit_cells(self) -> Array:
        """(n, nc, np): the tied cell k = arrives(s) (2 np - 1) + offset(c, p) of each
        state, crossing bin and paddle bin."""
        arrive = self.arrives(np.arange(self.n_states)).astype(int)
        return arrive[:, None, None] * self.n_offsets + self.offsets()[None, :, :]

    def mirror_states(self) -> Array:
        """(n,): the state m(s) of the ball mirrored y -> -y, (ix, iy, ih) -> (ix, ny - 1 -
        iy, nh - 1 - ih): the y-edges are symmetric about 0, and sector k's centre angle
        (k + 1/2) 2 pi / nh negated is sector nh - 1 - k's."""
        ix, iy, ih = self.unravel(np.arange(self.n_states))
        return self.index(ix, self.ny - 1 - iy, self.headings - 1 - ih)

    def heading_angles(self) -> Array:
        """Centre angle (rad) of each sector: (k + 1/2) 2 pi / nh."""
        return (np.arange(self.headings) + 0.5) * 2.0 * math.pi / self.headings

    def index(self, ix: Array, iy: Array, ih: Array) -> Array:
        """Flat state index s = (ix ny + iy) nh + ih."""
        return (np.asarray(ix) * self.ny + np.asarray(iy)) * self.headings + np.asarray(ih)

    def unravel(self, s: Array) -> tuple[Array, Array, Array]:
        """(ix, iy, ih) of flat indices."""
        rest, ih = np.divmod(np.asarray(s), self.headings)
        ix, iy = np.divmod(rest, self.ny)
        return ix, iy, ih

    def state_of(self, x: Array, y: Array, vx: Array, vy: Array) -> Array:
        """The state holding each point (positions clipped to the grid)."""
        ix = np.clip(np.searchsorted(self.x_edges, x, side="right") - 1, 0, self.nx - 1)
        iy = np.clip(np.searchsorted(self.y_edges, y, side="right") - 1, 0, self.ny - 1)
        angle = np.mod(np.arctan2(vy, vx), 2.0 * math.pi)
        ih = np.minimum((angle / (2.0 * math.pi) * self.headings).astype(int), self.headings - 1)
        return self.index(ix, iy, ih)

    def reduced_priors(self) -> tuple[Array, Array]:
        """Each state's reduced prior N(rE_s, rC) over (bx, by, bvx, bvy): the bin's
        centre, the heading's velocity at the typical speed; rC the moments of a uniform
        bin (w^2 / 12) and of the sector's arc (speed 2 pi / nh)^2 / 12 per velocity axis.
        Computed once per grid (read-only arrays)."""
        return self._reduced_priors

    @functools.cached_property
    def _reduced_priors(self) -> tuple[Array, Array]:
        xc = 0.5 * (self.x_edges[:-1] + self.x_edges[1:])
        yc = 0.5 * (self.y_edges[:-1] + self.y_edges[1:])
        angles = self.heading_angles()
        s = np.arange(self.n_states)
        ix, iy, ih = self.unravel(s)
        means = np.stack(
            [
                xc[ix],
                yc[iy],
                self.speed * np.cos(angles[ih]),
                self.speed * np.sin(angles[ih]),
            ],
            axis=1,
        )
        wx, wy = np.diff(self.x_edges)[0], np.diff(self.y_edges)[0]
        arc = self.speed * 2.0 * math.pi / self.headings
        cov = np.diag([wx**2 / 12, wy**2 / 12, arc**2 / 12, arc**2 / 12])
        means.flags.writeable = cov.flags.writeable = False
        return means, cov


def discretise(bins: Bins, mean: Array, cov: Array) -> Array:
    """q(s) from level 3's ball belief N(mean, cov) over (bx, by, bvx, bvy), by Bayesian
    model reduction: q(s) = softmax(dF_s), dF_s = ln int N(theta; mean, cov) r_s(theta) /
    p(theta) d theta with r_s the state's reduced prior (:meth:`Bins.reduced_priors`) and p
    the broad full prior N(0, diag(FULL_PRIOR_SD^2))."""
    rE, rC = bins.reduced_priors()
    pC = np.diag(FULL_PRIOR_SD**2)
    q, _ = posterior_over_states(
        np.asarray(mean, float), np.asarray(cov, float), np.zeros(4), pC, rE, rC=rC
    )
    return q


def discretise_paddle(bins: Bins, y: float, var: float) -> Array:
    """q(p) from level 3's paddle belief N(y, var), by model reduction against each bin's
    N(centre, w^2 / 12) (as :func:`discretise`)."""
    w = bins.paddle_width
    q, _ = posterior_over_states(
        np.array([y]),
        np.array([[max(var, 1e-12)]]),
        np.zeros(1),
        np.array([[PADDLE_PRIOR_SD**2]]),
        bins.paddle_y[:, None],
        rC=np.array([[w**2 / 12]]),
    )
    return q


def discretise_crossing(bins: Bins, known: bool, y: float, var: float) -> Array:
    """o_crossing: level 3's predicted crossing N(y, var) by model reduction against each
    crossing bin's N(centre, w_c^2 / 12) (as :func:`discretise`; one-dimensional, so
    :func:`.link.bmr_scalar`); flat when none is known (``known`` false: no prediction
    says anything of it)."""
    if not known:
        return np.full(bins.n_crossing, 1.0 / bins.n_crossing)
    dF, _, _ = _crossing_reduction(bins, y, var)
    return softmax(dF)


def crossing_within_bins(bins: Bins, known: bool, y: float, var: float) -> Array:
    """(nc,): where within each crossing bin the crossing lies, relative to the centre of
    the paddle bin it pairs with: sE_c - y_p(c), sE_c the reduced posterior mean of level
    3's N(y, var) under bin c's reduced prior N(centre_c, w_c^2 / 12) (the model reduction
    :func:`discretise_crossing` scores; :func:`.link.bmr_scalar`). The hit mapping ties a
    hit to the crossing's offset from the paddle, c - p, so a target held in bin u at
    offset c - u is met exactly at y_c - (y_p(c) - y_p(u)): the bin's centre moved by this
    residual. Zeros when no crossing is known."""
    if not known:
        return np.zeros(bins.n_crossing)
    _, sE, _ = _crossing_reduction(bins, y, var)
    return sE - bins.paddle_y


def _crossing_reduction(bins: Bins, y: float, var: float) -> tuple[Array, Array, Array]:
    """:func:`.link.bmr_scalar` of N(y, var) (floored at 1e-12), obtained under the broad
    N(0, PADDLE_PRIOR_SD^2), against each crossing bin's N(centre_c, w_c^2 / 12)."""
    edges = bins.crossing_edges
    centres, widths = 0.5 * (edges[:-1] + edges[1:]), np.diff(edges)
    return bmr_scalar(y, max(var, 1e-12), 0.0, PADDLE_PRIOR_SD**2, centres, widths**2 / 12)


def crossing_transitions(bins: Bins) -> Array:
    """B_c (nc, nc, 1) = (1 - eps) I + eps / nc with eps = min(1, v dt / L): see the module
    docstring (the crossing holds through a flight; a paddle line, met every L / v s, makes
    a new one)."""
    n = bins.n_crossing
    eps = min(1.0, bins.speed * bins.dt / bins.line_gap)
    return ((1.0 - eps) * np.eye(n) + eps / n)[:, :, None]


def rules_transitions(bins: Bins, physics: PhysicsConfig, samples: int, seed: int) -> Array:
    """B_s (n, n) from the game's rules, by sampling: per state, ``samples`` balls uniform
    over its bin and sector with a speed uniform over the serve's range fly dt, reflected
    by the walls (|y| = h) and at both paddle lines (returned), and are binned again;
    column s holds where its samples went."""
    rng = np.random.default_rng(seed)
    n, k = bins.n_states, samples
    ix, iy, ih = bins.unravel(np.repeat(np.arange(n), k))
    x = rng.uniform(bins.x_edges[ix], bins.x_edges[ix + 1])
    y = rng.uniform(bins.y_edges[iy], bins.y_edges[iy + 1])
    width = 2.0 * math.pi / bins.headings
    angle = (ih + rng.uniform(0.0, 1.0, ih.shape)) * width
    speed = rng.uniform(physics.serve_speed_min, physics.serve_speed_max, ih.shape)
    vx, vy = speed * np.cos(angle), speed * np.sin(angle)
    x, vx = _reflect_x(x + vx * bins.dt, vx, bins.x_edges[0], bins.x_edges[-1])
    y_unfolded = y + vy * bins.dt
    vy = np.where(world.mirrored(y_unfolded), -vy, vy)
    y = world.fold(y_unfolded)
    dest = bins.state_of(x, y, vx, vy)
    B = np.zeros((n, n))
    np.add.at(B, (dest, np.repeat(np.arange(n), k)), 1.0 / k)
    return B


def _reflect_x(x: Array, vx: Array, lo: float, hi: float) -> tuple[Array, Array]:
    """A ball past a paddle line is returned: mirrored back in, vx negated."""
    low, high = x < lo, x > hi
    x = np.where(low, 2 * lo - x, np.where(high, 2 * hi - x, x))
    return x, np.where(low | high, -vx, vx)


def paddle_transitions(bins: Bins, paddle_speed: float) -> Array:
    """B_p (np, np, np): under target u the paddle in bin p moves toward u by r = paddle_speed
    dt / w bins: floor(r) + 1 bins with probability frac(r), floor(r) bins otherwise, never
    past u."""
    n = bins.n_paddle
    r = paddle_speed * bins.dt / bins.paddle_width
    whole, frac = math.floor(r), r - math.floor(r)
    B = np.zeros((n, n, n))
    for u in range(n):
        for p in range(n):
            step = int(np.sign(u - p))
            for moved, weight in ((whole, 1.0 - frac), (whole + 1, frac)):
                to = p + step * min(moved, abs(u - p))
                B[to, p, u] += weight
    return B


def hit_likelihood(bins: Bins) -> Array:
    """The rules' p(o_intero | k) per tied cell k = (arrives, offset), (3, 2, 2 np - 1):
    see the module docstring."""
    n = bins.n_states
    s = np.arange(n)
    arrive = bins.arrives(s)
    vx = bins.speed * np.cos(bins.heading_angles()[bins.unravel(s)[2]])
    wx = float(np.diff(bins.x_edges)[0])
    meets = float(np.mean(np.minimum(-vx[arrive] * bins.dt / wx, 1.0))) if arrive.any() else 0.0
    reach = world.PADDLE_HALF_LENGTH + world.BALL_RADIUS
    edges = bins.crossing_edges
    y0, y1 = edges[:-1][:, None], edges[1:][:, None]
    lo, hi = bins.paddle_y[None, :] - reach, bins.paddle_y[None, :] + reach
    covered_cp = np.clip(np.minimum(y1, hi) - np.maximum(y0, lo), 0.0, None) / (y1 - y0)
    offsets = bins.offsets().ravel()
    covered = np.bincount(offsets, covered_cp.ravel(), bins.n_offsets) / np.bincount(
        offsets, minlength=bins.n_offsets
    )
    A = np.empty((3, 2, bins.n_offsets))
    A[HIT] = [np.zeros_like(covered), meets * covered]
    A[MISS] = [np.zeros_like(covered), meets * (1.0 - covered)]
    A[NOTHING] = 1.0 - A[HIT] - A[MISS]
    A = (1.0 - 3 * OUTCOME_FLOOR) * A + OUTCOME_FLOOR
    return A / A.sum(axis=0, keepdims=True)


def preferences(hit_nats: float, miss_nats: float) -> Array:
    """ln C over (nothing, hit, miss), normalised (ln softmax)."""
    return dm.normalise_C([np.array([0.0, hit_nats, -miss_nats])])[0]


def arrival_clock(bins: Bins, q_ball: Array, B_ball: Transitions, horizon: int) -> Array:
    """B_z (2 (H + 1), 2 (H + 1), 1): the ball's arrival unrolled on a clock, for planning.

    A step's interoceptive outcome (a hit or a miss during the step from tau to tau + 1) is
    scored against the ball and its crossing at the step's start and the paddle at its end,
    p_(tau + 1), where the step's action took it (:meth:`Counts.learn` learns it so): a
    ball that meets the line within the coming step is met by the paddle the first action
    moves, so the first action's choice is judged by it. The engine scores the states after
    each transition, (z, c, p)_(tau + 1), so the clock state reached at tau + 1 carries the
    arrival of the step that began at tau.

    The hit mapping sees a ball state s only through arrives(s) (its tied cells), and the
    ball is not controlled: under every policy its marginal at step tau is B_s^tau q(s), so
    the expected free energy of a mean-field rollout needs only q_tau(a) = sum_s
    [arrives(s) = a] (B_s^tau q(s))(s). A chain z = (tau, a) whose transition moves the clock
    on and draws a from the step just begun, B_z[(tau + 1, a'), (tau, a)] = q_tau(a'), has
    z_(tau + 1) ~ q_tau (from z_0 of :func:`arrival_start`), so planning over (z, c, p)
    gives the same G as over (s_tau, c, p_(tau + 1)) at 2 (H + 1) states instead of nx ny nh.
    The last clock state stays where it is."""
    arrive = bins.arriving
    q, marg = np.asarray(q_ball, float), []
    for _ in range(horizon):
        p = float(q[arrive].sum())
        marg.append([1.0 - p, p])
        q = B_ball @ q
    marg = np.asarray(marg)
    n = 2 * (horizon + 1)
    B = np.zeros((n, n, 1))
    for tau in range(horizon + 1):
        nxt = min(tau + 1, horizon)
        B[2 * nxt : 2 * nxt + 2, 2 * tau : 2 * tau + 2, 0] = marg[nxt - 1][:, None]
    return B


def arrival_start(bins: Bins, q_ball: Array, horizon: int) -> Array:
    """q(z_0): the clock at 0, a ~ q_0(a) (see :func:`arrival_clock`; the engine scores
    only the states after a transition, so z_0's split is never judged)."""
    p = float(np.asarray(q_ball)[bins.arriving].sum())
    z = np.zeros(2 * (horizon + 1))
    z[:2] = 1.0 - p, p
    return z


def hold_policies(n_paddle: int, horizon: int) -> Array:
    """Policies (np, horizon, 3) over (ball, crossing, paddle): policy u holds target bin u
    at every step; the ball and crossing factors have one (null) action."""
    policies = np.zeros((n_paddle, horizon, 3), dtype=np.int64)
    policies[:, :, 2] = np.arange(n_paddle)[:, None]
    return policies


@dataclass(frozen=True)
class Transitions:
    """B_s = E[Dir(b)] as an operator: b = sparse counts + a flat pseudo-count c on every
    entry, B[:, j] = (b[:, j] + c) / (sum_i b[i, j] + n c). ``B @ X`` for X (n,) or (n, k)
    costs the counts' nonzeros, not n^2 (the ball's transitions are local: a few states per
    column)."""

    counts: sparse.csc_matrix
    flat: float

    @functools.cached_property
    def scale(self) -> Array:
        """1 / (sum_i b[i, j] + n c) per column j (once per instance: learning makes new
        counts, and so a new Transitions, never changes these in place)."""
        n = self.counts.shape[0]
        return 1.0 / (np.asarray(self.counts.sum(axis=0)).ravel() + n * self.flat)

    def __matmul__(self, X: Array) -> Array:
        X = np.asarray(X, dtype=float)
        scale = self.scale
        w = X * scale if X.ndim == 1 else X * scale[:, None]
        out = np.asarray(self.counts @ w)
        return out + self.flat * w.sum(axis=0) if self.flat else out

    def dense(self) -> Array:
        """The full matrix (small grids and tests only)."""
        return (self.counts.toarray() + self.flat) * self.scale[None, :]


# The counts file's layout: 2, the hit mapping tied by (arrival, crossing - paddle offset);
# files of another layout are refused, naming it.
COUNTS_FORMAT = 2


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the OS allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# A pair (s', s) holding less than this share of a step's one transition count is left
# out of it. The pairs' shares q(s') q(s) sum to 1, so a step adds at most 1 / LEARN_CUTOFF
# entries, and as many mirrored (:func:`mirrored_pairs`), whatever the beliefs: a soft
# belief has every state nonzero, and its outer product would fill all n^2 counts (and
# every later step's cost with them). A belief spread over more than about
# 1 / LEARN_CUTOFF pairs (a lost ball) adds nothing: it says nothing of where a ball in a
# given state goes.
LEARN_CUTOFF = 1e-3


def transition_pairs(q_after: Array, q_before: Array) -> tuple[Array, Array, Array]:
    """(rows s', columns s, shares q(s') q(s)) of the pairs whose share is at least
    LEARN_CUTOFF; not renormalised, so a step counts only as much as its beliefs are sure."""
    to = np.flatnonzero(q_after >= LEARN_CUTOFF)  # a share's factors are each >= it
    frm = np.flatnonzero(q_before >= LEARN_CUTOFF)
    share = np.outer(q_after[to], q_before[frm])
    i, j = np.nonzero(share >= LEARN_CUTOFF)
    return to[i], frm[j], share[i, j]


def mirror_tied(share: Array) -> Array:
    """A share over the offsets c - p (index c - p + np - 1, length 2 np - 1) tied with its
    mirror: share(k) + share(-k) at k and at -k, share(0) at 0 (the offset that is its own
    mirror), so cells k and -k receive what either was given (see the module docstring)."""
    tied = share + share[::-1]
    centre = len(share) // 2
    tied[centre] = share[centre]
    return tied


def mirrored_pairs(
    rows: Array, cols: Array, share: Array, mirror: Array
) -> tuple[Array, Array, Array]:
    """The transition pairs (s', s) with their mirrors (m(s'), m(s)) added, each with the
    pair's share (a pair that is its own mirror once): summed, every pair then holds its own
    share and its mirror's (see the module docstring)."""
    m_rows, m_cols = mirror[rows], mirror[cols]
    other = (m_rows != rows) | (m_cols != cols)
    return (
        np.concatenate([rows, m_rows[other]]),
        np.concatenate([cols, m_cols[other]]),
        np.concatenate([share, share[other]]),
    )


@dataclass
class Counts:
    """The Dirichlet counts level 4 learns: a (3, 2 (2 np - 1)) of the tied hit mapping (one
    per cell k = (arrives, offset): :meth:`Bins.hit_cells`); the ball's transitions as
    sparse counts b (n, n; column s: where a ball in s went) with a flat pseudo-count on
    every entry; and the grid they belong to (a saved file from another grid is refused)."""

    a: Array
    b: sparse.csc_matrix
    flat: float
    shape: tuple[int, int, int, int]  # (nx, ny, headings, paddle bins)
    cells: Array  # (n, nc, np): the tied cell of every state, crossing bin and paddle bin
    mirror: Array  # (n,): each state's mirror y -> -y (Bins.mirror_states)

    @classmethod
    def initial(cls, bins: Bins, physics: PhysicsConfig, intero: InteroConfig) -> Counts:
        """The rules' prior, prior_counts per column (OUTCOME_FLOOR of them spread flat: no
        transition impossible); naive: one count per column spread flat, nothing else
        (everything is then learned from play)."""
        n = bins.n_states
        shape = (bins.nx, bins.ny, bins.headings, bins.n_paddle)
        cells = bins.hit_cells()
        if intero.naive:
            return cls(
                a=np.full((3, bins.n_hit_cells), 1.0 / 3),
                b=sparse.csc_matrix((n, n)),
                flat=1.0 / n,
                shape=shape,
                cells=cells,
                mirror=bins.mirror_states(),
            )
        B = rules_transitions(bins, physics, intero.rule_samples, intero.seed)
        k = intero.prior_counts
        return cls(
            a=k * hit_likelihood(bins).reshape(3, -1),
            b=sparse.csc_matrix(k * (1.0 - OUTCOME_FLOOR) * B),
            flat=k * OUTCOME_FLOOR / n,
            shape=shape,
            cells=cells,
            mirror=bins.mirror_states(),
        )

    def transitions(self) -> Transitions:
        """B_s = E[Dir(b)]."""
        return Transitions(self.b, self.flat)

    def clock_cells(self, horizon: int) -> Array:
        """(2 (H + 1), nc, np): the tied cell of each arrival-clock state z = (tau, a) (see
        :func:`arrival_clock`), crossing bin and paddle bin."""
        n_off = self.a.shape[1] // 2
        offsets = self.cells[0] % n_off  # (nc, np): the same for every state
        arrive = np.tile([0, 1], horizon + 1)
        return arrive[:, None, None] * n_off + offsets[None]

    def state_counts(self, horizon: int) -> Array:
        """a as seen by each (z, c, p), (3, 2 (H + 1), nc, np): its tied cell's counts (what
        novelty weighs)."""
        return self.a[:, self.clock_cells(horizon)]

    def hit_mapping(self, horizon: int) -> Array:
        """A_intero[o, z, c, p] = E[Dir(a)] of its tied cell over the arrival clock's states
        (:func:`arrival_clock`), normalised over outcomes."""
        mean = self.a / self.a.sum(axis=0, keepdims=True)
        return mean[:, self.clock_cells(horizon)]

    def learn(
        self,
        o: Array,
        q_ball: Array,
        q_crossing: Array,
        q_paddle: Array,
        q_ball_after: Array | None,
        lr: float,
    ) -> None:
        """One step learned: a[:, k] += lr o q(k), q(k) = sum over (s, c, p) in k of q(s)
        q(c) q(p) (the tied cells' share of the beliefs), o the outcome of the step (what
        happened during it), q(s) and q(c) the beliefs at its start and q(p) the paddle's at
        its end (where the step's action took the paddle that met the ball; planning scores
        a step so: :func:`arrival_clock`); b += lr q(s') (x)
        q(s) when the step continued the same rally (q_ball_after = q(s'), its end's belief;
        None: not), over the pairs that hold a share of it (:func:`transition_pairs`). Both
        are tied with their mirrors y -> -y (:func:`mirror_tied`, :func:`mirrored_pairs`)."""
        n_off = self.a.shape[1] // 2
        arrive = self.cells[:, 0, 0] >= n_off  # (c, p) = (0, 0) is offset index np - 1 < n_off
        q_arrive = float(q_ball[arrive].sum())
        q_offset = mirror_tied(np.convolve(q_crossing, q_paddle[::-1]))  # c - p + np - 1
        q_cell = np.concatenate([(1.0 - q_arrive) * q_offset, q_arrive * q_offset])
        self.a += lr * np.outer(o, q_cell)
        if q_ball_after is not None:
            rows, cols, share = transition_pairs(q_ball_after, q_ball)
            rows, cols, share = mirrored_pairs(rows, cols, share, self.mirror)
            if len(share):
                step = sparse.csc_matrix((lr * share, (rows, cols)), shape=self.b.shape)
                self.b = self.b + step

    def save(self, path: str | os.PathLike, t: float = 0.0, steps: int = 0) -> None:
        """Write the counts to ``path`` (npz) whole or not at all: into a temporary file
        beside it, flushed to the disk (fsync), then renamed over it and the rename made
        durable (the folder fsynced): a run stopped or killed mid-write, or a machine that
        loses power, leaves the old file. ``t`` and ``steps``: the sim time and the steps
        of play they hold (:meth:`stamp` reads them back)."""
        path = Path(path)
        b = self.b.tocoo()
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    version=np.array(COUNTS_FORMAT),
                    a=self.a,
                    b_data=b.data,
                    b_row=b.row,
                    b_col=b.col,
                    flat=np.array(self.flat),
                    shape=np.array(self.shape),
                    t=np.array(float(t)),
                    steps=np.array(int(steps)),
                )
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            _fsync_folder(path.parent)
        finally:
            tmp.unlink(missing_ok=True)

    def digest(self) -> str:
        """A short fingerprint of the counts (sha256 of a, b's entries in order, the flat
        count): equal counts, equal digests, so a resumed process can be checked against
        the file it resumed from."""
        b = self.b.tocsc()
        b.sum_duplicates()
        b.sort_indices()
        h = hashlib.sha256()
        for part in (self.a, b.data, b.indices, b.indptr, np.array(self.flat)):
            h.update(np.ascontiguousarray(part).tobytes())
        return h.hexdigest()[:16]

    @staticmethod
    def stamp(path: str | os.PathLike) -> tuple[float, int]:
        """(t, steps) a counts file was saved with ((0, 0) when it has none); ValueError
        naming the file when it is unreadable."""
        try:
            with np.load(path) as f:
                t = float(f["t"]) if "t" in f.files else 0.0
                return t, int(f["steps"]) if "steps" in f.files else 0
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not a level 4 counts file ({exc})") from None

    @classmethod
    def load(cls, path: str | os.PathLike, bins: Bins) -> Counts:
        """Counts saved by :meth:`save`; refused (ValueError naming the file) when they are
        unreadable, negative, not finite, or belong to another grid."""
        want = (bins.nx, bins.ny, bins.headings, bins.n_paddle)
        n = bins.n_states
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such counts file")
        try:
            with np.load(path) as f:
                version = int(f["version"]) if "version" in f.files else 1
                if version != COUNTS_FORMAT:
                    raise ValueError(
                        f"{path}: counts format {version}, this build reads {COUNTS_FORMAT}"
                    )
                a, flat = f["a"].astype(float), float(f["flat"])
                shape = tuple(int(v) for v in f["shape"])
                data, row, col = f["b_data"], f["b_row"], f["b_col"]
        except (OSError, KeyError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not a level 4 counts file ({exc})") from None
        except ValueError as exc:
            if str(exc).startswith(f"{path}: counts format"):
                raise
            raise ValueError(f"{path}: not a level 4 counts file ({exc})") from None
        if shape != want or a.shape != (3, bins.n_hit_cells):
            raise ValueError(f"{path}: counts for grid {shape}, this config has {want}")
        bad_index = len(row) and (row.min() < 0 or col.min() < 0 or max(row.max(), col.max()) >= n)
        if bad_index or not (np.isfinite(a).all() and np.isfinite(data).all()):
            raise ValueError(f"{path}: counts out of range or not finite")
        if a.min() <= 0 or (len(data) and data.min() < 0) or not flat >= 0:
            raise ValueError(f"{path}: counts must be positive")
        b = sparse.csc_matrix((data.astype(float), (row, col)), shape=(n, n))
        return cls(
            a=a, b=b, flat=flat, shape=shape, cells=bins.hit_cells(), mirror=bins.mirror_states()
        )
