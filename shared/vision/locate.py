"""Where the ball lies under a foveal sample: its position from the Haar details it left.

The weak models say *what* a sample shows; this says *where* the ball is, given that it is
there. A ball is a bright disk of known radius and contrast on a flat table, and the Haar
transform is linear, so the triplet a ball centred at p leaves in a level-k cell is

    d_k(p) = c sum_(r, s) K_k[r, s] a_p(r, s)

with K_k the level-k detail kernels (H, V, D) of the cell's 2^k x 2^k pixels (read off
pywt itself, so its conventions are ours), a_p the disk's pixel coverage (exact area
fractions, supersampled) and c the ball's contrast over the table. The likelihood of the
sample's triplets v_k under a ball at p is N(v_k; d_k(p), sigma^2 I) over its cells; on
a lattice of candidate centres (half-pixel steps) over the block where the ball was seen
it gives the posterior under a flat prior, moment-matched to a Gaussian in world metres.
Fine acuity samples many levels and pins the ball to about a pixel; an h = 5 gist
(one 32 px cell) still tells which quadrant it is in.

A paddle whose x and size are known but whose y is not (the opponent's: the agent does
not feel it) is fitted jointly: its triplets R(y_o) for y_o on a lattice over its travel
(flat prior), the ball's posterior marginalised over them. Without it a ball at the
opponent's face is located several cm into the paddle, and confidently so.

Tables: for each level and each half-pixel phase of the centre, d_k as a function of the
disk's integer offset from the cell is one cross-correlation of K_k with the coverage
patch, computed once.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import pywt

from shared import geometry as geo
from shared import world

from .wavelets import MODE, WAVELET

Array = np.ndarray
T = TypeVar("T")

BALL_RADIUS_PX = world.BALL_RADIUS / geo.METRES_PER_PIXEL
STEP_PX = 0.5  # the lattice of candidate centres
SUPERSAMPLE = 16  # coverage sub-samples per pixel side
HALF = int(np.ceil(BALL_RADIUS_PX + 1.0))  # coverage patch half size: (2 HALF + 1) px a side
# Rendered contrast of the ball over the table (world.Grey), and the triplets' noise: what
# the disk model leaves unexplained (rendering's edges, a paddle nearby), calibrated
# against real frames (tests/test_vision_locate.py measures the errors).
CONTRAST = world.Grey().ball - world.Grey().table
NOISE_SD = 0.08
# Variance (px^2) added to every estimate: the disk model is exact only up to the renderer's
# edge rounding, which leaves fine-acuity estimates about 0.25 px off.
FLOOR_VAR_PX = 0.3**2
# Lattice step (px) of an unknown paddle's y: finer than a pixel, so each pixel row's
# coverage gets its share of the flat prior.
PADDLE_STEP_PX = 0.25
# Lattices kept by (cells, box) and paddle places by (cells, line): the eye lands on a few
# hundred block centres, so the same sample cells and boxes come back (half of them within
# a few serves). An entry holds at most about 250 kB (h = 5's box), the cache 32 MB.
CACHE_SIZE = 128


@dataclass(frozen=True)
class PaddleLine:
    """A paddle of known x, half extents (m) and contrast whose y is unknown, anywhere in
    |y| <= travel (m) with a flat prior: the opponent's, which level 3 does not sense."""

    x: float
    half: tuple[float, float]
    contrast: float
    travel: float


@dataclass(frozen=True)
class PaddleHypotheses:
    """A free paddle's places that a sample tells apart (:meth:`BallLocator.paddle_hypotheses`).

    R (n_h, n_cells, 3): the triplets each leaves; ln_prior (n_h,): its share of the flat
    prior over the travel; y, y_var (n_h,): the mean and spread (a uniform's, (n step)^2 /
    12) of the lattice places it stands for. The last may be "elsewhere" (R = 0, y NaN).
    """

    R: Array
    ln_prior: Array
    y: Array
    y_var: Array

    @staticmethod
    def none(n_cells: int) -> PaddleHypotheses:
        """No place of the paddle touches the sample."""
        return PaddleHypotheses(np.zeros((0, n_cells, 3)), np.zeros(0), np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.ln_prior)


@dataclass(frozen=True)
class PaddleFix:
    """Where a sample puts the free paddle: p_in, the posterior probability that it touches
    the sample (not elsewhere on its travel), and given that its y's mean and variance
    (m, m^2)."""

    p_in: float
    y: float
    var: float


@dataclass(frozen=True)
class Located:
    """:meth:`BallLocator.locate_with_evidence`'s answer: the ball's mean (2,) and covariance
    (2, 2) in world metres, ln B (ball in the box against none) and the free paddle's fix
    (None: no free paddle given, or none of its places touches the sample)."""

    mean: Array
    cov: Array
    log_bf: float
    paddle: PaddleFix | None


def detail_kernels(k: int) -> Array:
    """K_k (3, 2^k, 2^k): the level-k (H, V, D) of cell (0, 0) per unit pixel, from pywt."""
    size = 1 << k
    basis = np.eye(size * size).reshape(size * size, size, size)
    details = pywt.wavedec2(basis, WAVELET, mode=MODE, level=k, axes=(-2, -1))[1]
    return np.stack([d[:, 0, 0] for d in details]).reshape(3, size, size)


def coverage(phase: tuple[float, float], radius: float = BALL_RADIUS_PX) -> Array:
    """a_p: the fraction of each pixel of a (2 HALF + 1)^2 patch inside a disk whose
    centre sits at (HALF + phase_row, HALF + phase_col) in the patch's continuous pixel
    coordinates (pixel (i, j) spans [i, i + 1) x [j, j + 1))."""
    n = 2 * HALF + 1
    sub = (np.arange(n * SUPERSAMPLE) + 0.5) / SUPERSAMPLE
    dy = sub[:, None] - (HALF + phase[0])
    dx = sub[None, :] - (HALF + phase[1])
    inside = (dy**2 + dx**2 <= radius**2).astype(float)
    return inside.reshape(n, SUPERSAMPLE, n, SUPERSAMPLE).mean(axis=(1, 3))


def correlate_full(K: Array, a: Array) -> Array:
    """The full 2-D cross-correlation C[m, n] = sum_(i, j) K[i, j] a[i - m + r - 1, j - n
    + c - 1] (a of shape (r, c), zero outside it), shape K + a - 1 per axis: K's copies
    shifted to every place of the flipped patch a, each weighed by its pixel (the same
    numbers as ``scipy.signal.correlate2d(K, a, "full")`` to rounding; scipy.signal
    itself takes about a second to import)."""
    (kr, kc), (ar, ac) = K.shape, a.shape
    out = np.zeros((kr + ar - 1, kc + ac - 1))
    flipped = a[::-1, ::-1]
    for p in range(ar):
        for q in range(ac):
            out[p : p + kr, q : q + kc] += flipped[p, q] * K
    return out


def _filled(lo: Array, hi: Array) -> tuple[Array, Array]:
    """The pixels [first, stop) a span [lo, hi) (continuous pixel coordinates) fills as the
    renderer does, by pixel centres (no multisampling): centre i + 1/2 lies in [lo, hi)
    iff ceil(lo - 1/2) <= i < ceil(hi - 1/2)."""
    return np.ceil(np.asarray(lo) - 0.5).astype(int), np.ceil(np.asarray(hi) - 0.5).astype(int)


def _filled_rows(ys: Array, half_y: float) -> tuple[Array, Array]:
    """The image rows [first, stop) a rectangle centred at each world y in ys, half_y
    tall either way, fills (rows run down the y axis)."""
    top, _ = geo.world_to_pixel(0.0, np.asarray(ys) + half_y)
    bottom, _ = geo.world_to_pixel(0.0, np.asarray(ys) - half_y)
    return _filled(top, bottom)


def _log_sum_exp(a: Array, axis: int) -> Array:
    """ln sum exp(a) along axis, shifted by the maximum (np.logaddexp.reduce is many times
    slower on the (candidates x hypotheses) arrays here)."""
    top = np.max(a, axis=axis, keepdims=True)
    return np.squeeze(top, axis=axis) + np.log(np.sum(np.exp(a - top), axis=axis))


@dataclass(frozen=True)
class BallLocator:
    """Posterior over the ball's centre from a foveal sample (see the module docstring)."""

    tables: tuple[Array, ...]  # per level: (phases 2 x 2, 3, offsets, offsets)
    kernels: tuple[Array, ...]  # per level: K_k (3, 2^k, 2^k)
    contrast: float = CONTRAST
    noise_sd: float = NOISE_SD
    # What depends only on the sample's cells and the box (or the paddle's line), never on
    # the coefficients: computed once per key, kept for CACHE_SIZE keys (least recent out).
    # Read-only by contract; the answers are the same arrays either way.
    _cache: collections.OrderedDict = field(
        default_factory=collections.OrderedDict, compare=False, repr=False
    )

    @classmethod
    def build(cls, contrast: float = CONTRAST, noise_sd: float = NOISE_SD) -> BallLocator:
        phases = (0.0, STEP_PX)
        tables, kernels = [], []
        for k in range(1, geo.N_LEVELS + 1):
            K = detail_kernels(k)
            kernels.append(K)
            per_phase = []
            for py in phases:
                for px in phases:
                    a = coverage((py, px))
                    per_phase.append(np.stack([correlate_full(K[i], a) for i in range(3)]))
            tables.append(np.stack(per_phase))
        return cls(
            tables=tuple(tables), kernels=tuple(kernels), contrast=contrast, noise_sd=noise_sd
        )

    def rectangle(self, cells: Array, centre: Array, half: Array, contrast: float) -> Array:
        """(n_cells, 3) triplets a flat rectangle leaves in the sample's cells: K_k against
        the pixels whose centres it covers (as the renderer fills them: it does not
        multisample), times its contrast over the table.

        centre, half: world (x, y) of its centre and half extents (a paddle, whose place
        level 3 knows): subtracted from the sample so the ball is located against it.
        """
        ys = np.array([float(centre[1])])
        return self.rectangles(cells, float(centre[0]), ys, half, contrast)[0]

    def rectangles(self, cells: Array, x: float, ys: Array, half: Array, contrast: float) -> Array:
        """(len(ys), n_cells, 3): :meth:`rectangle` for rectangles centred at (x, y) for each
        y in ys, at once (the columns covered are the same for all; the rows are not)."""
        ys = np.asarray(ys, dtype=float)
        out = np.zeros((len(ys), len(cells), 3))
        _, c_lo = geo.world_to_pixel(x - half[0], 0.0)
        _, c_hi = geo.world_to_pixel(x + half[0], 0.0)
        c_first, c_stop = _filled(c_lo, c_hi)
        r_first, r_stop = _filled_rows(ys, half[1])
        for j, (k, row, col) in enumerate(np.asarray(cells, dtype=int)):
            size = 1 << k
            cc = col * size + np.arange(size)
            inside_c = ((cc >= c_first) & (cc < c_stop)).astype(float)
            if not inside_c.any():
                continue
            rr = row * size + np.arange(size)
            inside_r = (rr[None, :] >= r_first[:, None]) & (rr[None, :] < r_stop[:, None])
            per_row = self.kernels[k - 1] @ inside_c  # (3, size): each row's share
            out[:, j] = inside_r.astype(float) @ per_row.T
        return contrast * out

    def paddle_hypotheses(self, cells: Array, line: PaddleLine) -> PaddleHypotheses:
        """:meth:`_paddle_hypotheses`, kept per (cells, line)."""
        cells = np.asarray(cells, dtype=int)
        key = ("paddle", cells.tobytes(), cells.shape, line)

        def build() -> PaddleHypotheses:
            places = self._paddle_hypotheses(cells, line)
            for a in (places.R, places.ln_prior, places.y, places.y_var):
                a.flags.writeable = False
            return places

        return self._cached(key, build)

    def _cached(self, key: tuple, build: Callable[[], T]) -> T:
        """The cache's value for key, built (and the oldest key dropped) when absent."""
        cache = self._cache
        value = cache.get(key)
        if value is None:
            value = cache[key] = build()
            if len(cache) > CACHE_SIZE:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return value

    def _paddle_places(self, line: PaddleLine) -> tuple[Array, Array, Array, Array]:
        """The line's distinct places, kept per line (they do not depend on the sample):
        a y standing for each, how many lattice places it stands for, their mean and
        spread (y_var = (n step)^2 / 12).

        The lattice runs PADDLE_STEP_PX apart over the travel; places that fill the same
        pixel rows (the renderer fills by pixel centres) leave the same triplets in any
        sample, so they make one hypothesis, their shares of the prior summed. Such places
        run together along y."""

        def build() -> tuple[Array, Array, Array, Array]:
            step = PADDLE_STEP_PX * geo.METRES_PER_PIXEL
            ys = np.arange(-line.travel, line.travel + 1e-12, step)
            rows = np.stack(_filled_rows(ys, line.half[1]), axis=1)
            _, first, inverse, counts = np.unique(
                rows, axis=0, return_index=True, return_inverse=True, return_counts=True
            )
            y_mean = np.bincount(inverse.ravel(), weights=ys) / counts
            places = (ys[first], counts, y_mean, (counts * step) ** 2 / 12.0)
            for a in places:
                a.flags.writeable = False
            return places

        return self._cached(("paddle places", line), build)

    def _paddle_hypotheses(self, cells: Array, line: PaddleLine) -> PaddleHypotheses:
        """line's paddle at each y on a PADDLE_STEP_PX lattice over its travel that touches
        the sample, and one hypothesis of none (the paddle elsewhere, R = 0) carrying the
        rest of the flat prior; no hypotheses at all when no place on the travel touches
        the sample."""
        ys, counts, y_mean, y_var = self._paddle_places(line)
        R = self.rectangles(cells, line.x, ys, line.half, line.contrast)
        touches = np.abs(R).sum(axis=(1, 2)) > 0
        if not touches.any():
            return PaddleHypotheses.none(len(cells))
        ln_prior = np.log(counts[touches].astype(float))
        R, y_mean, y_var = R[touches], y_mean[touches], y_var[touches]
        n_away = int(counts[~touches].sum())
        if n_away:
            R = np.concatenate([R, np.zeros((1, len(cells), 3))])
            ln_prior = np.append(ln_prior, np.log(n_away))
            y_mean, y_var = np.append(y_mean, np.nan), np.append(y_var, np.nan)
        return PaddleHypotheses(R, ln_prior - np.logaddexp.reduce(ln_prior), y_mean, y_var)

    def predicted(self, cells: Array, rows: Array, cols: Array) -> Array:
        """d_k(p) (n_candidates, n_cells, 3) for candidate centres (rows, cols), continuous
        image pixel coordinates on the half-pixel lattice."""
        out = np.zeros((len(rows), len(cells), 3))
        for j, (k, row, col) in enumerate(np.asarray(cells, dtype=int)):
            size = 1 << k
            local_r, local_c = rows - row * size, cols - col * size
            base_r, base_c = np.floor(local_r), np.floor(local_c)
            phase = (
                np.round((local_r - base_r) / STEP_PX) * 2 + np.round((local_c - base_c) / STEP_PX)
            ).astype(int)
            # correlate2d 'full': index m = n + 2 HALF for a patch starting at pixel n.
            m_r = (base_r - HALF).astype(int) + 2 * HALF
            m_c = (base_c - HALF).astype(int) + 2 * HALF
            table = self.tables[k - 1]
            ok = (m_r >= 0) & (m_r < table.shape[2]) & (m_c >= 0) & (m_c < table.shape[3])
            out[ok, j] = table[phase[ok], :, m_r[ok], m_c[ok]]
        return self.contrast * out

    def locate(
        self,
        cells: Array,
        coeffs: Array,
        box_rows: tuple[float, float],
        box_cols: tuple[float, float],
        others: Array | None = None,
        free_paddle: PaddleLine | None = None,
    ) -> tuple[Array, Array]:
        """Mean (2,) and covariance (2, 2) in world metres (x, y) of the ball's centre, from
        the sample (cells (n, 3) rows (k, row, col), coeffs (n, 3)), with a flat prior over
        the pixel box [box_rows) x [box_cols) (where the ball was seen); others (n, 3): the
        triplets known objects leave there (:meth:`rectangle`), taken off first;
        free_paddle: a paddle whose y is unknown, fitted jointly and marginalised. Non-finite
        coefficients raise ValueError (nothing can be said of where the ball is).

        p(p | v) ∝ sum_o p(o) exp(-|v - R_o - d(p)|^2 / (2 sigma^2)) on the half-pixel
        lattice, o the paddle's hypotheses (:meth:`paddle_hypotheses`; one, R = 0, without
        it); the moments carry the lattice's own spread (STEP^2 / 12 per axis) and
        FLOOR_VAR_PX, in world metres.
        """
        found = self.locate_with_evidence(cells, coeffs, box_rows, box_cols, others, free_paddle)
        return found.mean, found.cov

    def locate_with_evidence(
        self,
        cells: Array,
        coeffs: Array,
        box_rows: tuple[float, float],
        box_cols: tuple[float, float],
        others: Array | None = None,
        free_paddle: PaddleLine | None = None,
    ) -> Located:
        """:meth:`locate`, ln B, the log Bayes factor of a ball somewhere in the box (flat
        prior over the lattice) against none,

            ln B = ln mean_p p(v | p) - ln p(v | no ball),  p(v | no ball) = sum_o p(o)
            N(v; R_o, sigma^2 I),

        which tells a ball beside a paddle, which the weak models' labels give to the
        paddle (the larger object), from the paddle alone; and the free paddle's posterior
        over its places o, the ball present or not at even odds:

            p(o | v) ∝ p(o) [mean_p N(v; R_o + d(p), sigma^2 I) + N(v; R_o, sigma^2 I)].
        """
        seen = np.asarray(coeffs, dtype=float)
        if not np.isfinite(seen).all():
            raise ValueError("a foveal sample with non-finite coefficients cannot be located")
        if others is not None:
            seen = seen - others
        R, C, D, sq_d = self._lattice(np.asarray(cells, dtype=int), box_rows, box_cols)
        places = (
            self.paddle_hypotheses(cells, free_paddle)
            if free_paddle is not None
            else PaddleHypotheses.none(len(cells))
        )
        paddles, ln_prior = places.R, places.ln_prior
        if not len(places):
            paddles, ln_prior = np.zeros((1, *seen.shape)), np.zeros(1)
        V = seen.reshape(1, -1) - paddles.reshape(len(paddles), -1)  # (n_h, F)
        sq_v = (V**2).sum(axis=1)
        sq = sq_v[None, :] - 2.0 * D @ V.T + sq_d[:, None]
        scale = 0.5 / self.noise_sd**2
        log_joint = -scale * sq  # ln p(v | p, o) up to a constant, (candidates, places)
        log_lik = _log_sum_exp(log_joint + ln_prior[None, :], axis=1)
        log_absent = float(_log_sum_exp(-scale * sq_v + ln_prior, axis=0))
        log_bf = float(_log_sum_exp(log_lik, axis=0)) - np.log(len(log_lik)) - log_absent
        w = np.exp(log_lik - log_lik.max())
        w /= w.sum()
        mean_rc = np.array([w @ R, w @ C])
        d = np.stack([R - mean_rc[0], C - mean_rc[1]])
        cov_rc = (d * w) @ d.T + np.eye(2) * (STEP_PX**2 / 12 + FLOOR_VAR_PX)
        x, y = geo.pixel_to_world(mean_rc[0], mean_rc[1])
        fix = None
        if len(places):
            with_ball = _log_sum_exp(log_joint, axis=0) - np.log(len(R))
            fix = _paddle_fix(places, ln_prior + np.logaddexp(with_ball, -scale * sq_v))
        mean = np.array([float(x), float(y)])
        return Located(mean, geo.pixel_cov_to_world(cov_rc), log_bf, fix)

    def _lattice(
        self, cells: Array, box_rows: tuple[float, float], box_cols: tuple[float, float]
    ) -> tuple[Array, Array, Array, Array]:
        """The candidate centres (rows R, cols C: the half-pixel lattice over the box), d(p)
        flattened (candidates, 3 n_cells) and |d(p)|^2 per candidate, kept per (cells,
        box)."""
        box = (float(box_rows[0]), float(box_rows[1]), float(box_cols[0]), float(box_cols[1]))
        key = ("lattice", cells.tobytes(), cells.shape, box)

        def build() -> tuple[Array, Array, Array, Array]:
            r = np.arange(box[0], box[1] + 1e-9, STEP_PX)
            c = np.arange(box[2], box[3] + 1e-9, STEP_PX)
            R, C = np.meshgrid(r, c, indexing="ij")
            R, C = R.ravel(), C.ravel()
            D = self.predicted(cells, R, C).reshape(len(R), -1)
            for a in (R, C, D):
                a.flags.writeable = False
            sq_d = (D**2).sum(axis=1)
            sq_d.flags.writeable = False
            return R, C, D, sq_d

        return self._cached(key, build)


def _paddle_fix(places: PaddleHypotheses, log_post: Array) -> PaddleFix:
    """The fix from unnormalised log posteriors over the places: p_in the mass off
    "elsewhere", y's moments given in (each place's own spread included)."""
    here = np.isfinite(places.y)
    log_in = _log_sum_exp(log_post[here], axis=0)
    p_in = float(np.exp(log_in - _log_sum_exp(log_post, axis=0)))
    q = np.exp(log_post[here] - log_in)  # normalised over the places in the sample
    y = float(q @ places.y[here])
    var = float(q @ (places.y_var[here] + (places.y[here] - y) ** 2))
    return PaddleFix(p_in, y, var)
