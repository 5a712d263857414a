"""Levels 1+2 as a core: choose where to look, carry the eye there, learn from what it sees.

Every 1 / mdp_rate_hz of sim time (a fixation) the discrete level (:mod:`.mdp`):

1. scores the fixation that just ended: the newest foveal sample taken at the chosen
   acuity with the eye inside the chosen block is recognised by the weak models
   (``WeakModels.recognise``: q(what | sample)), and that soft outcome updates q(B)
   exactly (a sample they call a paddle, by the ball locator's Bayes factor instead);
   a fixation whose eye never landed teaches nothing;
2. publishes ``sensory/belief``: q(B); the sighting, level 3's ball evidence (where the
   ball lies in the block, from the sample's Haar details: :class:`BallLocator`; or
   beside it, in the sample's coarser cells, when the block itself read empty); the
   what and where posteriors (where: Bayesian model reduction of the oculomotor cause,
   the cell the eye most likely landed on); and the opponent's paddle's y when the
   sample showed it (the locator fits it beside the ball), which level 3 tracks;
3. forms the prior for the next fixation: level 3's Gaussian prediction for the
   fixation's end integrated over the cells, times what this level alone has found since
   the ball was last seen (its negative findings, diffused over each fixation: the own
   transition), when that prediction is fresh; else q(B) diffused;
4. picks the next saccade (L, h) by expected free energy (what the look will show, and
   how well it will place the ball against level 3's prediction:
   :meth:`SensoryCore._place_information`) and hands its block centre to the oculomotor
   DEM as the attracting location.

At the eye rate (rate_hz) the DEM (:class:`.oculomotor.EyeBelief`) steps on the sensed eye
position and its action goes out as ``camera/cmd/eye`` with the chosen acuity.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

from shared import geometry as geo
from shared import world
from shared.config import Config
from shared.messages import EyeCmd, Fovea, Message, ProprioBelief, SensoryBelief
from shared.service import Output, Subscription
from shared.vision.locate import (
    BALL_RADIUS_PX,
    FLOOR_VAR_PX,
    STEP_PX,
    BallLocator,
    Located,
    PaddleFix,
    PaddleLine,
)
from shared.vision.model import WeakModels

from . import mdp
from .oculomotor import EyeBelief, landing_probability, landing_time

FOVEA_TOPIC = "camera/fovea"
PROPRIO_TOPIC = "proprio/belief"
EYE_CMD_TOPIC = "camera/cmd/eye"
BELIEF_TOPIC = "sensory/belief"
GRID_LEVEL = 3  # the MDP's grid: 16 x 32 cells of 8 x 8 px
N_BEST = 5  # G values reported
# Candidate ball centres reach this far (px) outside the block: a ball overlapping it is seen.
BALL_REACH_PX = math.ceil(BALL_RADIUS_PX)
# ln B (nats) beyond which a sample the weak models did not call the ball holds it: beside
# a paddle (called a paddle), or in the sample's coarser cells around an empty block.
BALL_IN_SAMPLE_NATS = 3.0
# The most a sample called a paddle may count against the ball in its block (nats): the
# locator's ln B without the ball is about -1.6; the floor guards against an overconfident
# noise model where the disk model fits badly (a ball half under the paddle).
PADDLE_FINDING_NATS = 3.0
# The locator's posterior that the opponent's paddle lies in a sample's cells beyond which
# the sample counts as a sighting of it (an h <= 4 sample that shows it gives 0.999 or more,
# an h = 5 sample's one triplet 0.78 to 1; one that does not, up to 0.21).
OPPONENT_SEEN_P = 0.9
# Level 3's opponent y counts as known, and its blocks are foreseen to read "opponent",
# within this standard deviation (m).
OPPONENT_KNOWN_SD = 0.05
# s_h^2 (m^2), h = 1..5: how well an acuity-h sample places a ball it holds (see
# SensoryCore._place_information): a quadrant of its finest cell, plus the locator's lattice
# and floor variances.
PLACE_VAR_M2 = (
    (2.0 ** np.arange(5)) ** 2 / 12 + STEP_PX**2 / 12 + FLOOR_VAR_PX
) * geo.METRES_PER_PIXEL**2
# Due times are k / rate; a tick a hair early still counts.
TIME_EPS = 1e-9

Array = np.ndarray


def saccade_targets(model: mdp.SaccadeModel) -> tuple[Array, Array]:
    """Every saccade's target and how near the eye must come to land in its block: the
    normalised centre of block_h(L), (5, n, 2) (the level-3 cell for h <= 3, the aligned 2 x
    2 or 4 x 4 block, the level-h cell the sample will cover, for h = 4, 5), and the
    block's half extent, (5, 1, 2)."""
    centres = model.block_centres(geo.grid_centres_norm(GRID_LEVEL))
    half = np.array(mdp.BLOCK_CELLS, dtype=float)[:, None, None] * geo.cell_half_norm(GRID_LEVEL)
    return centres, half


def block_centre(model: mdp.SaccadeModel, L: int, h: int) -> Array:
    """Normalised centre of block_h(L) (see saccade_targets)."""
    return saccade_targets(model)[0][h - 1, L]


def widened(r: slice, c: slice) -> tuple[tuple[int, int], tuple[int, int]]:
    """A pixel block's row and column spans widened by BALL_REACH_PX on every side: where
    the centre of a ball that overlaps the block can lie."""
    reach = BALL_REACH_PX
    return (r.start - reach, r.stop + reach), (c.start - reach, c.stop + reach)


def predicted_at(p: ProprioBelief, when: float) -> tuple[Array, Array]:
    """Level 3's predicted ball moments at sim time ``when``: linear interpolation between
    the two predictions that bracket it (the nearest one outside their span)."""
    t = np.asarray(p.pred_t, dtype=float)
    if when <= t[0] or len(t) == 1:
        return p.pred_mean[0], p.pred_cov[0]
    if when >= t[-1]:
        return p.pred_mean[-1], p.pred_cov[-1]
    i = int(np.searchsorted(t, when))
    w = (when - t[i - 1]) / (t[i] - t[i - 1])
    mean = (1 - w) * p.pred_mean[i - 1] + w * p.pred_mean[i]
    return mean, (1 - w) * p.pred_cov[i - 1] + w * p.pred_cov[i]


class SensoryCore:
    """Levels 1+2: the saccadic MDP and the oculomotor DEM (see the module docstring)."""

    name = "sensory"

    def __init__(self, cfg: Config, vision: WeakModels) -> None:
        s = cfg.sensory
        self.cfg = s
        self.rate_hz = s.rate_hz
        self.period = 1.0 / s.mdp_rate_hz
        self.subscriptions = {
            FOVEA_TOPIC: Subscription(Fovea, latest=True),
            PROPRIO_TOPIC: Subscription(ProprioBelief, latest=True),
        }
        if "acuity" not in vision.confusion:
            raise ValueError("the vision model holds no acuity confusions: train it anew")
        R = mdp.confusion_rows(mdp.acuity_confusion(vision.confusion["acuity"]))
        rows, cols = geo.level_shape(GRID_LEVEL)
        self.model = mdp.SaccadeModel.preferring_ball(R, s.ball_preference, rows=rows, cols=cols)
        self.vision = vision
        self._player_x, self._opponent_x = cfg.physics.player_x, cfg.physics.opponent_x
        self.x_edges, self.y_edges = geo.grid_edges_world(GRID_LEVEL)
        self.centres = geo.grid_centres_norm(GRID_LEVEL)
        self._play_area = world.play_area(cfg.physics)
        self._play_area_entropy = float(np.log(np.prod(self._play_area[1] - self._play_area[0])))
        self.eye = EyeBelief(
            speed_limit=cfg.camera.eye_speed, dt=1.0 / s.rate_hz, kappa=s.eye_kappa
        )
        self.rng = np.random.default_rng(s.seed)
        # Every saccade's target and how near the eye must come (normalised), for p_land.
        self._targets, self._target_half = saccade_targets(self.model)
        self._eye_speed, self._eye_tick = cfg.camera.eye_speed, 1.0 / s.rate_hz
        n = self.model.n_cells
        self.q = np.full(n, 1.0 / n)
        # What this level alone has found (its negative findings since the ball was last
        # seen), kept apart from q(B) so that level 3's prediction enters each prior once.
        self.own = np.full(n, 1.0 / n)
        self.fixation: tuple[int, int] | None = None  # (L, h) being carried out
        self.fixation_t = 0.0
        self.target = np.zeros(2)
        self.fovea: Fovea | None = None
        self.prediction: ProprioBelief | None = None
        self.landed: Array | None = None  # q(what) of the newest landed sample
        self.landed_t = 0.0  # the sim time of its frame
        self.landed_sample: tuple[Array, Array] | None = None  # its (cells, coeffs)
        # The fixation's samples at its acuity inside its block, oldest first, recognised
        # only when the fixation ends (_land): only the newest recognisable one is used.
        # A fixation holds about rate_hz / mdp_rate_hz of them; the bound (a second's
        # worth) only caps a decision come late.
        self._in_block: collections.deque[Fovea] = collections.deque(
            maxlen=max(1, math.ceil(s.rate_hz))
        )
        self.locator = BallLocator.build()
        # The opponent's paddle: its x and size known, its y not (no level senses it), so
        # the locator fits it beside the ball wherever a sample may hold it.
        grey = world.Grey()
        self.opponent_line = PaddleLine(
            x=cfg.physics.opponent_x,
            half=(world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH),
            contrast=grey.opponent - grey.table,
            travel=world.PADDLE_HALF_Y,
        )
        self.next_decision = -math.inf
        self._g_best = np.zeros(0)  # the lowest G of the newest decision
        self.fixations = self.landings = self.ball_seen = 0
        self.beside_paddle = 0  # samples called a paddle that held the ball beside it
        self.peripheral = 0  # samples called background that held the ball in coarser cells
        self.opponent_seen = 0  # fixations whose sample fixed the opponent's y

    def handle(self, topic: str, msg: Message) -> None:
        if topic == FOVEA_TOPIC and isinstance(msg, Fovea):
            self.fovea = msg
            self._score_sample(msg)
        elif topic == PROPRIO_TOPIC and isinstance(msg, ProprioBelief):
            self.prediction = msg

    def tick(self, t: float) -> list[Output]:
        out: list[Output] = []
        if t + TIME_EPS >= self.next_decision:
            out.extend(self._decide(t))
            self.next_decision = (math.floor(t / self.period + TIME_EPS) + 1) * self.period
        sensed = self.fovea.eye if self.fovea is not None else np.full(2, np.nan)
        command, _ = self.eye.step(np.asarray(sensed, dtype=float), self.target, t=t)
        h = self.fixation[1] if self.fixation is not None else 5
        out.append(
            (EYE_CMD_TOPIC, EyeCmd(t=t, vx=float(command[0]), vy=float(command[1]), acuity=h))
        )
        return out

    # -- one fixation ---------------------------------------------------------------------
    def _score_sample(self, sample: Fovea) -> None:
        """Keep a sample taken at the chosen acuity inside the block for :meth:`_land`."""
        if self.fixation is None or len(sample.cells) == 0:
            return
        L, h = self.fixation
        row, col = geo.norm_to_cell(float(sample.eye[0]), float(sample.eye[1]), GRID_LEVEL)
        if sample.acuity != h or not self.model.in_block(
            int(row) * self.model.cols + int(col), L, h
        ):
            return
        self._in_block.append(sample)

    def _land(self) -> None:
        """q(what | sample) of the fixation's newest in-block sample that the weak models
        can score (finite), as landed (none: the eye never landed). Only that one is ever
        used, so the older ones are never recognised."""
        while self._in_block:
            sample = self._in_block.pop()
            q_what, _ = self.vision.recognise(sample.cells, sample.coeffs)
            if np.isfinite(q_what).all():
                self.landed = np.asarray(q_what, dtype=float)
                self.landed_t = float(sample.frame_t)
                self.landed_sample = (np.asarray(sample.cells), np.asarray(sample.coeffs))
                break
        self._in_block.clear()

    def _decide(self, t: float) -> list[Output]:
        out: list[Output] = []
        self._land()
        background = self._paddle_classes()
        if self.fixation is not None:
            L, h = self.fixation
            found = self._sighting(L, h)
            mean, cov, log_bf = found.mean, found.cov, found.log_bf
            opponent = self._opponent_sighting(found.paddle)
            peripheral = False
            if self._ball_beside_paddle(log_bf):
                self.landed = np.eye(mdp.N_CLASSES)[mdp.BALL]
                self.beside_paddle += 1
            elif self._ball_in_periphery(log_bf):
                mean, cov = self._peripheral_sighting()
                peripheral = True
                self.peripheral += 1
            what = self.landed if self.landed is not None else np.full(mdp.N_CLASSES, np.nan)
            if peripheral:  # the sample saw the ball, if not in the block looked at
                what = np.eye(mdp.N_CLASSES)[mdp.BALL]
            sighting = (mean, cov)
            ratio = shared_ratio = 1.0
            if self.landed is not None:
                ratio = self._finding_ratio(L, h, log_bf, background)
                self.q = self.model.reweigh(self.q, L, h, ratio)
                self.own = self._own_after(L, h, ratio, seen=peripheral)
                self.landings += 1
                self.ball_seen += int(np.argmax(what) == mdp.BALL)
                # A paddle reading's ratio stays here: see _finding_ratio.
                shared_ratio = 1.0 if self._paddle_reading() else ratio
            out.append((BELIEF_TOPIC, self._belief(t, what, sighting, shared_ratio, opponent)))
        prior = self._prior(t + self.period)
        G = self.model.expected_free_energy(
            prior, background, self._landing(), self._place_information(t + self.period)
        )
        alpha = self.cfg.alpha if self.cfg.selection == "sample" else None
        L, h = mdp.choose(G, alpha, self.rng)
        self.q, self.fixation, self.fixation_t = prior, (L, h), t
        self.target = self._targets[h - 1, L]
        self.landed = self.landed_sample = None
        self.fixations += 1
        self._g_best = np.sort(G.ravel())[:N_BEST]
        return out

    def _landing(self) -> Array | None:
        """p_land (5, n): whether the eye, from where it is sensed now, lands in each block
        in time for a sample within the fixation (oculomotor.landing_time; None before the
        eye is sensed, or with cfg.landing_aware off)."""
        eye = None if self.fovea is None else np.asarray(self.fovea.eye, dtype=float)
        if not self.cfg.landing_aware or eye is None or not np.isfinite(eye).all():
            return None
        t_land = landing_time(
            eye, self._targets, self._target_half, self._eye_speed, self.cfg.eye_kappa
        )
        return landing_probability(t_land, self.period, self._eye_tick)

    def _place_information(self, when: float) -> Array | None:
        """I_h (5,): what an acuity-h sample holding the ball tells of where it lies, in
        nats, against level 3's prediction at ``when`` (None with place_information off or
        no fresh prediction),

            I_h = sum over x, y of 1/2 ln(1 + var_a / s_h^2),

        the information of a Gaussian prior var_a by a finding of variance s_h^2, per axis.
        s_h^2 = (2^(h-1) px)^2 / 12 + the locator's lattice and floor variances: a sample's
        level-k triplet says in which half of its cell, across and along, the ball lies, so
        its finest cell (level h, 2^h px) places a ball only within a quadrant of it
        (uniform over 2^(h-1) px a side), an upper bound that holds for any table and
        ball (the disk's coverage of the quadrant's edges can only tell more)."""
        p = self._fresh_prediction(when)
        if not self.cfg.place_information or p is None:
            return None
        _, cov = predicted_at(p, when)
        var = np.clip(np.diag(np.asarray(cov, dtype=float)), 0.0, None)
        return 0.5 * np.log1p(var[None, :] / PLACE_VAR_M2[:, None]).sum(axis=1)

    def _prior(self, when: float) -> Array:
        """The prior over B for the next fixation (and o(B) advanced by the fixation).

        With level 3's prediction fresh: p(B) ∝ N_cells(B; mean, cov) o(B), the prediction
        at ``when`` integrated over the cells times o(B), this level's own findings since
        the ball was last seen diffused over the fixation (the own transition). Without
        it: q(B) diffused, which o(B) becomes.

        The product keeps what this level alone knows: a block just found empty stays
        unlikely even where level 3's Gaussian, which cannot hold a hole, still predicts
        the ball. o(B) holds none of level 3's predictions: multiplying a diffused q(B)
        that already holds the last one by the next would raise the prediction to a power
        over the fixations, and a lost ball's table-wide prediction (sd 0.84 x 0.42 m) would
        shrink into a search of the middle, never reaching the ends where the ball is.
        """
        p = self._fresh_prediction(when)
        if p is None:
            self.own = self._diffused(self.q)  # all this level knows is its own
            return self.own
        self.own = self._diffused(self.own)
        prior = self.own * self._top_down(*predicted_at(p, when))
        return prior / prior.sum()

    def _fresh_prediction(self, when: float) -> ProprioBelief | None:
        """Level 3's newest belief if its prediction still holds at ``when``: at most
        prediction_timeout_s (plus a fixation) old and with horizons; else None."""
        p = self.prediction
        if (
            p is None
            or not len(p.pred_t)
            or when - p.t > self.cfg.prediction_timeout_s + self.period
        ):
            return None
        return p

    def _top_down(self, mean: Array, cov: Array) -> Array:
        """Level 3's prediction N(mean, cov) integrated over the cells; a prediction no more
        certain than "somewhere in play" (its differential entropy 1/2 ln((2 pi e)^2 |cov|)
        at least that of a uniform over the play area, ln |area|) is taken as that uniform.

        A lost ball's prediction is the moments of that uniform: as a Gaussian it still
        peaks at the table's centre (there 20 times its density at a corner of the play
        area), and a search led by it does not reach the ends, where a ball deflected along
        a paddle's face goes.
        """
        floor = self.cfg.prior_floor
        entropy = 0.5 * np.linalg.slogdet(2.0 * math.pi * math.e * np.asarray(cov))[1]
        if entropy >= self._play_area_entropy:
            return mdp.box_cell_prior(*self._play_area, self.x_edges, self.y_edges, floor)
        return mdp.gaussian_cell_prior(mean, cov, self.x_edges, self.y_edges, floor=floor)

    def _diffused(self, q: Array) -> Array:
        s = self.cfg
        return mdp.diffuse(q, self.model.rows, self.model.cols, s.diffusion_stay, s.prior_floor)

    def _finding_ratio(self, L: int, h: int, log_bf: float, background: Array | None) -> float:
        """The fixation's likelihood ratio p(finding | ball in block_h(L)) / p(finding |
        elsewhere): the weak models' soft outcome's (SaccadeModel.likelihood_ratio), but
        for a sample they call a paddle, the locator's Bayes factor B = exp(ln B) (ball
        and paddle against the paddle alone), within exp(-PADDLE_FINDING_NATS) and
        exp(BALL_IN_SAMPLE_NATS) (beyond which the ball counts as seen).

        The weak models give a block to its largest object, so "paddle" says nothing of
        the ball; the locator's disk model does (a paddle block without the ball gives ln B
        about -1.6, one with the ball beside the paddle far more). Taken as saying nothing
        (ratio 1), a look at a paddle's block would teach nothing and stay the best look,
        and a search would look there again and again. Only this level's search takes it:
        sent up, such weak misses at the player's paddle (a ball beside it can still give a
        negative ln B) would cut level 3's belief as the ball meets it.
        """
        if self._paddle_reading() and math.isfinite(log_bf):
            return math.exp(max(min(log_bf, BALL_IN_SAMPLE_NATS), -PADDLE_FINDING_NATS))
        return self.model.likelihood_ratio(L, h, self.landed, background)

    def _paddle_reading(self) -> bool:
        """Whether the weak models call the newest landed sample a paddle."""
        landed = self.landed
        return landed is not None and int(np.argmax(landed)) in (mdp.PLAYER, mdp.OPPONENT)

    def _own_after(self, L: int, h: int, ratio: float, seen: bool = False) -> Array:
        """o(B) after the finding of (L, h) with likelihood ratio ``ratio``: a sighting (the
        ball recognised, or ``seen`` outside the block) restarts it flat, for where a seen
        ball goes next level 3 predicts, and a ball seen here says nothing of the blocks
        found empty before; any other finding multiplies it by the finding's likelihood
        (the exact update)."""
        if seen or (int(np.argmax(self.landed)) == mdp.BALL and ratio > 1.0):
            return np.full(self.model.n_cells, 1.0 / self.model.n_cells)
        return self.model.reweigh(self.own, L, h, ratio)

    def _paddle_classes(self) -> Array | None:
        """c(L, h) from the paddles level 3 believes (None before level 3 speaks): the
        player's, which it feels, and the opponent's while level 3 knows its y to within
        OPPONENT_KNOWN_SD (from level 2's sightings of it and its policy).

        Not an opponent known only by its prior: marked at the centre, its blocks would be
        foreseen to read "paddle" whatever the ball did, so a look that read background
        while the opponent was elsewhere would have likelihood ratio 1 (both outcomes at the
        confusion floor): nothing learnt, the same look best again, and a search stuck on
        one block. A block that does hold it reads "paddle", which the locator's Bayes
        factor weighs (:meth:`_finding_ratio`).
        """
        p = self.prediction
        if p is None:
            return None
        half = (world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH)
        py, oy = ProprioBelief.PADDLE_Y, ProprioBelief.OPPONENT_Y
        paddles = [(mdp.PLAYER, self._player_x, float(p.mean[py]), *half)]
        if p.cov[oy, oy] <= OPPONENT_KNOWN_SD**2:
            paddles.append((mdp.OPPONENT, self._opponent_x, float(p.mean[oy]), *half))
        return mdp.paddle_classes(self.model, self.x_edges, self.y_edges, paddles)

    def _block_pixels(self, L: int, h: int) -> tuple[slice, slice]:
        """block_h(L)'s image slices: the level-max(h, 3) cell holding level-3 cell L."""
        k = max(h, GRID_LEVEL)
        row, col = divmod(L, self.model.cols)
        shift = k - GRID_LEVEL
        return geo.cell_pixel_block(geo.Cell(k, row >> shift, col >> shift))

    def _block_world(self, L: int, h: int) -> tuple[Array, Array]:
        """World corners of block_h(L): where a negative finding says the ball is not."""
        r, c = self._block_pixels(L, h)
        return geo.pixel_box_world((r.start, r.stop), (c.start, c.stop))

    def _sighting(self, L: int, h: int) -> Located:
        """The fixation's finding as level 3's ball evidence (ball_mean, ball_cov, metres),
        ln B, the sample's log Bayes factor for a ball in the block (-inf: no sample), and
        where the sample puts the opponent's paddle (None: it cannot tell).

        A sample that saw the ball: where in the block it lies, from the Haar details it
        left (:class:`BallLocator`: the likelihood of the sample's triplets under a disk at
        each candidate centre, over the block widened by the ball's radius, a flat prior,
        the felt player's paddle taken off and the opponent's fitted beside; about 3 mm at
        fine acuity, 5 cm from an h = 5 gist). It is the finding's own evidence, with
        nothing of level 3's prediction in it, so level 3 may fuse it as such. Otherwise:
        the widened block's own moments (a position uniform over it).
        """
        rows, cols = widened(*self._block_pixels(L, h))
        if self.landed is not None and self.landed_sample is not None:
            try:
                return self._locate_landed(rows, cols)
            except ValueError:  # non-finite triplets (the bus refuses them): the block alone
                pass
        lo, hi = geo.pixel_box_world(rows, cols)
        return Located((lo + hi) / 2, np.diag((hi - lo) ** 2 / 12), -math.inf, None)

    def _opponent_sighting(self, fix: PaddleFix | None) -> PaddleFix | None:
        """The sample's fix of the opponent's y when it showed the paddle (p_in at least
        OPPONENT_SEEN_P), else None: a fix that may be of an end just inside the sample's
        edge, or of nothing, is no sighting."""
        if fix is None or fix.p_in < OPPONENT_SEEN_P or not fix.var > 0.0:
            return None
        self.opponent_seen += 1
        return fix

    def _ball_beside_paddle(self, log_bf: float) -> bool:
        """Whether a sample the weak models call a paddle holds the ball beside it: their
        labels give a block to its largest object, so a ball at a paddle's face is
        "paddle" to them; the locator's Bayes factor (ball and paddle against the paddle
        alone) tells them apart (above 4 nats with the ball there at h <= 4, under -0.8
        without)."""
        return self._paddle_reading() and log_bf > BALL_IN_SAMPLE_NATS

    def _ball_in_periphery(self, log_bf: float) -> bool:
        """Whether a sample the weak models call background holds the ball in its coarser
        cells: they read the block's own finest cell, empty, while the level-4 and 5 cells
        around it show the ball, a few cm outside the block, and the locator's Bayes factor
        says so (far above BALL_IN_SAMPLE_NATS; an empty sample gives about -1.6). The block
        itself is still found empty."""
        landed = self.landed
        return (
            landed is not None
            and int(np.argmax(landed)) == mdp.BACKGROUND
            and log_bf > BALL_IN_SAMPLE_NATS
        )

    def _peripheral_sighting(self) -> tuple[Array, Array]:
        """Where the newest sample located a ball it holds outside the block: the locator
        over the sample's coarsest cell (level 5, which holds all its others) widened by the
        ball's reach, as :meth:`_sighting` but with that box."""
        k, row, col = (int(v) for v in self.landed_sample[0][-1])
        found = self._locate_landed(*widened(*geo.cell_pixel_block(geo.Cell(k, row, col))))
        return found.mean, found.cov

    def _locate_landed(self, rows: tuple[float, float], cols: tuple[float, float]) -> Located:
        """The locator on the newest landed sample over the pixel box rows x cols: the ball's
        mean and covariance (metres), ln B and the opponent's fix, the felt player's paddle
        taken off and the opponent's fitted beside."""
        cells, coeffs = self.landed_sample
        return self.locator.locate_with_evidence(
            cells, coeffs, rows, cols, self._player_paddle(cells), self.opponent_line
        )

    def _player_paddle(self, cells: Array) -> Array | None:
        """The triplets the player's paddle leaves in these cells, where level 3 has it
        (felt, so known to a millimetre), or None before level 3 speaks. The opponent's is
        not known: the locator fits it (``opponent_line``)."""
        if self.prediction is None:
            return None
        centre = np.array([self._player_x, float(self.prediction.mean[ProprioBelief.PADDLE_Y])])
        half = np.array([world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH])
        contrast = world.Grey().player - world.Grey().table
        return self.locator.rectangle(cells, centre, half, contrast)

    def _belief(
        self,
        t: float,
        what: Array,
        sighting: tuple[Array, Array],
        ratio: float,
        opponent: PaddleFix | None,
    ) -> SensoryBelief:
        L, h = self.fixation
        mean, cov = sighting
        lo, hi = self._block_world(L, h)
        where = self.eye.where_posterior(self.centres)
        cell = int(np.argmax(where))
        return SensoryBelief(
            t=t,
            q_ball=self.q.reshape(self.model.rows, self.model.cols).astype(np.float32),
            fixation=L,
            acuity=h,
            target=self.target.copy(),
            eye=self.eye.gf.x[0].copy(),
            what=np.nan_to_num(what, nan=0.0),
            where_cell=cell,
            where_p=float(min(max(where[cell], 0.0), 1.0)),
            g_best=self._g_best,
            fixation_t=self.fixation_t,
            ball_mean=mean,
            ball_cov=cov,
            sample_t=self.landed_t if self.landed is not None else t,
            block_lo=lo,
            block_hi=hi,
            block_ratio=float(min(max(ratio, 0.0), 1e12)),
            opponent_seen=opponent is not None,
            opponent_y=opponent.y if opponent is not None else 0.0,
            opponent_var=opponent.var if opponent is not None else 0.0,
        )

    def extra_stats(self) -> dict[str, Any]:
        return {
            "fixations": self.fixations,
            "landings": self.landings,
            "ball_seen": self.ball_seen,
            "ball_beside_paddle": self.beside_paddle,
            "ball_in_periphery": self.peripheral,
            "opponent_seen": self.opponent_seen,
        }
