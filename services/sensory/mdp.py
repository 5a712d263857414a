"""Level 2's discrete half: where to look, a one-step MDP over the ball's cell.

On the level-3 grid (16 x 32 cells of 8 x 8 px; DESIGN.md "Level 1+2 — sensory"):

- hidden factors: B, the ball's cell (512, not controlled); L, the fixation cell (512,
  controlled); h, the acuity (1..5, controlled);
- outcomes: *where* = L (exact proprioception, so it drops out of the planning below) and
  *what*, the class the foveal sample is recognised as (background, ball, player,
  opponent), with

      p(what | B, L, h) = R_h[ball]                           if B lies in block_h(L)
                          (s_h[c] R_h[ball] + (1 - s_h[c]) R_h[c] where c(L, h) is a paddle)
                        = R_h[c(L, h)]                        otherwise,

  block_h(L) the cells the acuity-h sample covers around L: L itself for h <= 3, the
  aligned 2 x 2 (h = 4) or 4 x 4 (h = 5) block of level-3 cells that holds L (the level-h
  cell under the eye); c(L, h) the class the block shows without the ball (a paddle's
  where one is known to be, else background); R_h[c] the measured recognition confusion
  p(recognised | true c) of an acuity-h sample against its level-max(h, 3) cell; s_h[c]
  the share of samples with the ball beside paddle c in which the ball is told apart
  (BESIDE_PADDLE_TOLD: the labels give the block to the paddle, and the ball locator's
  Bayes factor tells the ball, surely at h <= 4, from an h = 5 gist only sometimes);
- policies: one saccade (L, h), 2560 of them, scored by the expected free energy

      G(L, h) = KL[q(what | L, h) || C] + E_q(B)[H[p(what | B, L, h)]]       (risk + ambiguity)

  with q(what | L, h) = m I + (1 - m) R_h[c], m = q(B in block_h(L)), I the row for the
  ball in the block, and the ambiguity m H[I] + (1 - m) H[R_h[c]]: both need only the
  block masses m, box sums of q(B) (never the dense 4 x 512 x 512 x 5 likelihood); the
  sensory core adds what a look would tell of where the ball lies (see
  :meth:`SaccadeModel.expected_free_energy`);
- after the fixation the soft outcome r (the recognised class distribution) updates q(B)
  exactly: q(B) ∝ q(B) p(r | B, L, h), p(r | B) = r . p(what | B, L, h) (SPM's ln(O A)):
  seeing the ball concentrates q(B) in the block, not seeing it empties the block
  (inhibition of return); a paddle seen counts alike for every B (it hides the ball: see
  SaccadeModel.outcome_likelihoods; the sensory core weighs such a sample by the ball
  locator's Bayes factor instead, through SaccadeModel.reweigh).

Everything here is pure numpy on (rows, cols) grids; the node and the oculomotor DEM live
elsewhere.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

Array = np.ndarray

BACKGROUND, BALL, PLAYER, OPPONENT = range(4)
N_CLASSES = 4
N_ACUITY = 5
# Cells of the level-3 grid per block side at acuity h = 1..5.
BLOCK_CELLS = (1, 1, 1, 2, 4)
# Backgrounds whose outcome rows a model keeps (speed only: the rows are the same either way).
OUTCOME_ROWS_KEPT = 8
# Floor mixed into every confusion row: a recognition the held-out frames never showed is
# unlikely, not impossible (a zero would let one sample veto the ball's cell for good).
CONFUSION_FLOOR = 1e-3
# s_h[c]: the share of samples holding the ball beside paddle c (rows: background, ball,
# player, opponent; columns h = 1..5) in which the ball is told apart (the locator's ln B
# above 3, in samples the weak models call a paddle): every one at h <= 4 for both; at
# h = 5, about 0.9 beside the felt player's paddle (taken off first) and 0.6 beside the
# opponent's (fitted).
BESIDE_PADDLE_TOLD = np.array(
    [[1.0] * 5, [1.0] * 5, [1.0, 1.0, 1.0, 1.0, 0.9], [1.0, 1.0, 1.0, 1.0, 0.6]]
)


def confusion_rows(counts: Array, floor: float = CONFUSION_FLOOR) -> Array:
    """R (5, 4, 4): row-normalised counts p(recognised | true) per acuity, floored.

    R_h[c] = (1 - floor) counts_h[c] / sum(counts_h[c]) + floor / 4; a class never seen at
    some acuity gets the uniform row.
    """
    counts = np.asarray(counts, dtype=float)
    if counts.shape != (N_ACUITY, N_CLASSES, N_CLASSES) or np.any(counts < 0):
        raise ValueError(f"confusion counts of shape {counts.shape}, expected (5, 4, 4) >= 0")
    total = counts.sum(axis=2, keepdims=True)
    rows = np.where(total > 0, counts / np.where(total > 0, total, 1.0), 1.0 / N_CLASSES)
    return (1.0 - floor) * rows + floor / N_CLASSES


def acuity_confusion(confusion_acuity: Array) -> Array:
    """Counts (5, 4, 4) for this grid from the vision model's confusion_acuity[h-1, j-1]
    (acuity-h samples against their level-j cell, shared/vision): j = max(h, 3), the
    level-3 cell for h <= 3 (what this MDP's one-cell blocks mean) and the level-h cell,
    the aligned block, for h = 4, 5."""
    c = np.asarray(confusion_acuity, dtype=float)
    if c.shape != (N_ACUITY, N_ACUITY, N_CLASSES, N_CLASSES):
        raise ValueError(f"confusion_acuity of shape {c.shape}, expected (5, 5, 4, 4)")
    return np.stack([c[h - 1, max(h, 3) - 1] for h in range(1, N_ACUITY + 1)])


def entropy(p: Array) -> Array:
    """H[p] = -sum p ln p over the last axis."""
    return -np.sum(p * np.log(p), axis=-1)


def in_block(B: int, L: int, h: int, cols: int) -> bool:
    """Whether flat cell B lies in block_h(L) on a grid of ``cols`` columns: the same
    aligned block of BLOCK_CELLS[h - 1] cells a side."""
    size = BLOCK_CELLS[h - 1]
    (rb, cb), (rl, cl) = divmod(int(B), cols), divmod(int(L), cols)
    return rb // size == rl // size and cb // size == cl // size


@dataclass(frozen=True)
class SaccadeModel:
    """The generative model's constants: grid, confusions, preferences (see module doc).

    R: (5, 4, 4) confusion rows; ln_C: (4,) log preferences over *what* (normalised here);
    rows, cols: the grid (16 x 32 for the level-3 grid; smaller in tests).
    """

    R: Array
    ln_C: Array
    rows: int = 16
    cols: int = 32
    # What the block shows with and without the ball, and their entropies, per background
    # (the paddles' blocks move only when a paddle crosses a cell): kept for a few, least
    # recent out. Read-only by contract; never copied by dataclasses.replace.
    _outcomes: collections.OrderedDict = field(
        default_factory=collections.OrderedDict, init=False, compare=False, repr=False
    )

    @staticmethod
    def preferring_ball(R: Array, ball_nats: float, **grid: int) -> SaccadeModel:
        """C with ln C(ball) - ln C(other) = ball_nats ("follow the ball")."""
        ln_c = np.zeros(N_CLASSES)
        ln_c[BALL] = ball_nats
        return SaccadeModel(R=R, ln_C=ln_c - np.logaddexp.reduce(ln_c), **grid)

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    # -- blocks -----------------------------------------------------------------------------
    def block_masses(self, q: Array) -> Array:
        """m[h-1, L] = q(B in block_h(L)) for every acuity and fixation: (5, rows * cols)."""
        grid = np.asarray(q, dtype=float).reshape(self.rows, self.cols)
        return np.stack([self._block_sum(grid, size).ravel() for size in BLOCK_CELLS])

    def _block_sum(self, grid: Array, size: int) -> Array:
        """Each cell's aligned size x size block total, broadcast back to the cells."""
        if size == 1:
            return grid
        r, c = self.rows // size, self.cols // size
        sums = grid[: r * size, : c * size].reshape(r, size, c, size).sum(axis=(1, 3))
        out = np.repeat(np.repeat(sums, size, axis=0), size, axis=1)
        if out.shape != grid.shape:  # a grid not divisible by the block: edge blocks
            raise ValueError(f"grid {grid.shape} is not a multiple of {size} x {size} blocks")
        return out

    def in_block(self, B: int, L: int, h: int) -> bool:
        """Whether cell B lies in block_h(L) (the definition the box sums implement)."""
        return in_block(B, L, h, self.cols)

    # -- outcomes ---------------------------------------------------------------------------
    def outside_rows(self, background: Array | None = None) -> Array:
        """R_h[c(L, h)] (5, rows * cols, 4): what each block shows without the ball.

        background: (5, rows * cols) class index per acuity and fixation (a paddle class
        where one is predicted in the block); None: background everywhere.
        """
        if background is None:
            return np.broadcast_to(self.R[:, BACKGROUND][:, None, :], (N_ACUITY, self.n_cells, 4))
        return self.R[np.arange(N_ACUITY)[:, None], background]

    def inside_rows(self, background: Array | None = None) -> Array:
        """p(what | ball in block_h(L)) (5, rows * cols, 4) or, without paddles, (5, 1, 4):
        R_h[ball], mixed in a paddle's block with R_h[c] by the share s_h[c] of samples in
        which the ball is told apart from it (BESIDE_PADDLE_TOLD)."""
        ball = self.R[:, BALL][:, None, :]
        if background is None:
            return ball
        told = BESIDE_PADDLE_TOLD[background, np.arange(N_ACUITY)[:, None]][..., None]
        return told * ball + (1.0 - told) * self.outside_rows(background)

    def expected_free_energy(
        self,
        q: Array,
        background: Array | None = None,
        p_land: Array | None = None,
        place: Array | None = None,
    ) -> Array:
        """G[h-1, L] = risk + ambiguity for every saccade (L, h), by block masses.

        risk + ambiguity = -I - E_q(o)[ln C(o)], I = H[q(o)] - E_q(B)[H[p(o | B)]] the
        expected information gain. With p_land (5, n): the probability that the eye lands
        in the block in time for a sample, the sample, and so the information, comes only
        then, the outcome's preference still counted: G = -p_land I - E_q(o)[ln C(o)]. A
        search of a flat prior then looks near the eye first; without it, a search sends
        looks to blocks too far to reach within the fixation, which teach nothing.

        With place (5,): I_h, the information (nats) an acuity-h sample that holds the ball
        gives of where it is (``SensoryCore._place_information``), a second
        epistemic term: G -= p_land m I_h, the ball in the block with probability m."""
        m = self.block_masses(q)[..., None]  # (5, n, 1)
        inside, outside, h_inside, h_outside = self._outcome_rows(background)
        q_what = m * inside + (1.0 - m) * outside
        outcome_entropy = entropy(q_what)
        risk = -outcome_entropy - q_what @ self.ln_C
        ambiguity = m[..., 0] * h_inside + (1.0 - m[..., 0]) * h_outside
        G = risk + ambiguity
        if p_land is not None:
            G = G + (1.0 - p_land) * (outcome_entropy - ambiguity)
        if place is not None:
            gain = m[..., 0] * np.asarray(place, dtype=float)[:, None]
            G = G - (gain if p_land is None else p_land * gain)
        return G

    def _outcome_rows(self, background: Array | None) -> tuple[Array, Array, Array, Array]:
        """(inside_rows, outside_rows, H[inside], H[outside]) for this background, kept
        for the last OUTCOME_ROWS_KEPT backgrounds."""
        if background is not None:
            background = np.asarray(background)
        key = None if background is None else (background.shape, background.tobytes())
        cache = self._outcomes
        rows = cache.get(key)
        if rows is None:
            inside, outside = self.inside_rows(background), self.outside_rows(background)
            rows = (inside, outside, entropy(inside), entropy(outside))
            for a in rows:
                a.flags.writeable = False
            cache[key] = rows
            if len(cache) > OUTCOME_ROWS_KEPT:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return rows

    def block_centres(self, centres: Array) -> Array:
        """(5, n, 2): the centre of block_h(L) for every acuity and fixation, from the
        cells' centres (n, 2) (the mean over the block's cells)."""
        grid = np.asarray(centres, dtype=float).reshape(self.rows, self.cols, 2)
        out = []
        for size in BLOCK_CELLS:
            sums = np.stack([self._block_sum(grid[..., k], size) for k in range(2)], axis=-1)
            out.append(sums.reshape(-1, 2) / size**2)
        return np.stack(out)

    def update(
        self, q: Array, L: int, h: int, recognised: Array, background: Array | None = None
    ) -> Array:
        """q(B | r) ∝ q(B) l(B): the exact posterior after one fixation (see
        outcome_likelihoods for l)."""
        q = np.asarray(q, dtype=float).ravel()
        lik_in, lik_out = self.outcome_likelihoods(L, h, recognised, background)
        post = q * np.where(self.block_mask(L, h), lik_in, lik_out)
        total = post.sum()
        if not total > 0 or not np.isfinite(total):
            return q  # an outcome the model calls impossible everywhere: keep the prior
        return post / total

    def outcome_likelihoods(
        self, L: int, h: int, recognised: Array, background: Array | None = None
    ) -> tuple[float, float]:
        """l(B) = r . p(what | B, L, h) for B in block_h(L) and for B outside, the soft
        outcome r's likelihood (SPM's ln(O A)), with one exception: a paddle class
        recognised counts the same wherever the ball is (p = 1 in both). A paddle in the
        block hides the ball (the labels give a block to its largest object), and the
        opponent's paddle is not known at all, so the class alone says nothing of the
        ball; taking it as "no ball here" would push the belief off a ball at the
        paddle's face, just when it is about to be returned."""
        r = np.asarray(recognised, dtype=float)
        out_row = self.outside_rows(background)[h - 1, L]
        inside = self.inside_rows(background)
        in_row = inside[h - 1, L if inside.shape[1] > 1 else 0]
        paddle = r[PLAYER] + r[OPPONENT]
        seen = (BACKGROUND, BALL)
        lik_in = float(r[[*seen]] @ in_row[[*seen]]) + paddle
        return lik_in, float(r[[*seen]] @ out_row[[*seen]]) + paddle

    def reweigh(self, q: Array, L: int, h: int, ratio: float) -> Array:
        """q(B | finding) ∝ q(B) (ratio if B lies in block_h(L), else 1): the exact posterior
        after a finding whose likelihood ratio for the ball being in the block is ``ratio``
        (:meth:`update` is this with its outcome's ratio; a sample the weak models call a
        paddle gets its ratio from the ball locator instead)."""
        q = np.asarray(q, dtype=float).ravel()
        if not (math.isfinite(ratio) and ratio > 0.0):
            return q  # a finding that says nothing usable: keep the prior
        post = q * np.where(self.block_mask(L, h), ratio, 1.0)
        return post / post.sum()

    def likelihood_ratio(
        self, L: int, h: int, recognised: Array, background: Array | None = None
    ) -> float:
        """p(r | B in block_h(L)) / p(r | B outside) (outcome_likelihoods): the finding's
        weight for the ball being in the block, below 1 for a negative finding."""
        lik_in, lik_out = self.outcome_likelihoods(L, h, recognised, background)
        return lik_in / lik_out

    def block_mask(self, L: int, h: int) -> Array:
        """Whether each cell lies in block_h(L) (n_cells,) bools."""
        size = BLOCK_CELLS[h - 1]
        rows, cols = np.divmod(np.arange(self.n_cells), self.cols)
        rl, cl = divmod(L, self.cols)
        return (rows // size == rl // size) & (cols // size == cl // size)


# --- priors over the ball's cell -------------------------------------------------------------


def gaussian_cell_prior(
    mean: Array,
    cov: Array,
    x_edges: Array,
    y_edges: Array,
    floor: float = 1e-6,
    sub: int = 4,
) -> Array:
    """p(B) ∝ (1 - floor) integral over cell B of N(z; mean, cov) + floor / n_cells; rows
    run along y (row 0 at y_edges[0]), columns along x. The Gaussian's mass off the grid is
    dropped, not spread over it: a prediction far off the table leaves the floor.

    Exact in y given x, and exact for a diagonal cov: each column is cut into ``sub``
    slices, p(B) = sum over slices s of P(x in s) P(y in [y0, y1] | x = x_s), with
    y | x ~ N(mu_y + (C_xy / C_xx)(x - mu_x), C_yy - C_xy^2 / C_xx) and x_s the slice's
    midpoint (the only approximation, zero when C_xy = 0).
    """
    x_edges, y_edges = np.asarray(x_edges, float), np.asarray(y_edges, float)
    cxx, cxy, cyy = float(cov[0][0]), float(cov[0][1]), float(cov[1][1])
    sx = np.sqrt(cxx)
    cuts = (x_edges[:-1, None] + np.diff(x_edges)[:, None] * np.linspace(0, 1, sub + 1)).ravel()
    # Slice edges along x, (cols * sub + 1,), in the columns' order.
    cuts = np.concatenate([cuts.reshape(-1, sub + 1)[:, :-1].ravel(), x_edges[-1:]])
    p_slice = np.abs(np.diff(ndtr((cuts - mean[0]) / sx)))  # P(x in slice)
    mid = 0.5 * (cuts[:-1] + cuts[1:])
    mu_y = mean[1] + cxy / cxx * (mid - mean[0])  # (slices,)
    sy = np.sqrt(max(cyy - cxy**2 / cxx, 1e-18))
    # abs: the edges may run either way (image rows run down the y axis).
    p_y = np.abs(np.diff(ndtr((y_edges[:, None] - mu_y[None, :]) / sy), axis=0))
    cols = len(x_edges) - 1
    cells = (p_y * p_slice[None, :]).reshape(len(y_edges) - 1, cols, sub).sum(axis=2).ravel()
    # The Gaussian's own mass on the grid, not renormalised: a prediction that has left the
    # table says little about where on it the ball is, and the floor takes over.
    mixed = (1.0 - floor) * cells + floor / cells.size
    return mixed / mixed.sum()


def box_cell_prior(
    lo: Array, hi: Array, x_edges: Array, y_edges: Array, floor: float = 1e-6
) -> Array:
    """p(B) ∝ (1 - floor) |cell B ∩ box| / |box| + floor / n_cells: a position uniform over
    the box lo <= z <= hi, integrated over the cells (rows along y, row 0 at y_edges[0];
    columns along x)."""
    x_edges, y_edges = np.asarray(x_edges, float), np.asarray(y_edges, float)

    def overlap(edges: Array, a: float, b: float) -> Array:
        first, second = np.minimum(edges[:-1], edges[1:]), np.maximum(edges[:-1], edges[1:])
        return np.clip(np.minimum(second, b) - np.maximum(first, a), 0.0, None)

    cells = np.outer(overlap(y_edges, lo[1], hi[1]), overlap(x_edges, lo[0], hi[0])).ravel()
    mixed = (1.0 - floor) * cells / cells.sum() + floor / cells.size
    return mixed / mixed.sum()


def paddle_classes(
    model: SaccadeModel,
    x_edges: Array,
    y_edges: Array,
    paddles: list[tuple[int, float, float, float, float]],
) -> Array:
    """c(L, h) (5, rows * cols): PLAYER / OPPONENT where a predicted paddle rectangle
    overlaps block_h(L), else BACKGROUND (a later paddle wins where two overlap).

    paddles: (class, x centre, y centre, half thickness, half length) in the edges' units.
    """
    classes = np.full((N_ACUITY, model.n_cells), BACKGROUND)
    lo_x, hi_x = np.minimum(x_edges[:-1], x_edges[1:]), np.maximum(x_edges[:-1], x_edges[1:])
    lo_y, hi_y = np.minimum(y_edges[:-1], y_edges[1:]), np.maximum(y_edges[:-1], y_edges[1:])
    for cls, x, y, hx, hy in paddles:
        cols = (hi_x > x - hx) & (lo_x < x + hx)
        rows = (hi_y > y - hy) & (lo_y < y + hy)
        touched = np.outer(rows, cols).astype(float).ravel()  # cells the paddle overlaps
        hit = model.block_masses(touched) > 0  # blocks holding any such cell
        classes[hit] = cls
    return classes


def diffuse(q: Array, rows: int, cols: int, stay: float = 0.6, floor: float = 1e-6) -> Array:
    """The level's own transition over one fixation: q'(B) = stay q(B) + (1 - stay) x the
    mean of its 8 neighbours (edges reflect), mixed with a uniform floor.

    Eight, not four: a ball at 2 m/s crosses up to about one cell per 40 ms fixation, as
    often diagonally as straight; a 4-neighbour kernel gives a diagonal step only the
    floor's mass and so vetoes level 3's prediction of it.
    """
    grid = np.asarray(q, dtype=float).reshape(rows, cols)
    padded = np.pad(grid, 1, mode="edge")
    box = sum(padded[r : r + rows, c : c + cols] for r in range(3) for c in range(3))
    neighbours = (box - grid) / 8.0
    out = (stay * grid + (1.0 - stay) * neighbours).ravel()
    out = out / out.sum()
    return (1.0 - floor) * out + floor / out.size


def choose(G: Array, alpha: float | None = None, rng: np.random.Generator | None = None):
    """(L, h) of the chosen saccade: argmin G (alpha None), else sampled from
    softmax(-alpha G) over all 5 x n policies."""
    flat = np.asarray(G, dtype=float).ravel()
    if alpha is None:
        index = int(np.argmin(flat))
    else:
        logits = -alpha * (flat - flat.min())
        p = np.exp(logits)
        index = int((rng or np.random.default_rng()).choice(flat.size, p=p / p.sum()))
    h0, L = divmod(index, G.shape[1])
    return L, h0 + 1
