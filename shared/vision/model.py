"""The weak generative models of the retina (Daucé 2018): one per cell and class.

For every pyramid cell u = (k, row, col) (10912 of them) and class z in
shared.world.CLASSES, the triplet v = (H, V, D) the cell holds is modelled as

    p(v | z, u) = p_{z,u}                                  if v is null,
                  (1 - p_{z,u}) N(v; mu_{z,u}, Sigma_{z,u})  otherwise,

where "null" means max_i |v_i| <= eps (the table is one flat grey, so a block without an
object edge has details exactly zero; eps only absorbs float32 rounding). The class
itself has a per-cell prior p(z | u), the frequency of label z at u in the training frames,
with a small pseudo-count where u's neighbours saw z so rarely that missing it at u is
chance (``class_prior``), and floored, so that a class never seen at u while common next
door (a paddle beside its line, beyond its travel) stays all but impossible there.

Estimation (``fit``) shrinks every cell toward its level's pooled statistics:

- Bernoulli: Beta prior with mean m_{z,k} (level k's pooled null fraction of class z) and
  a0 pseudo-counts:  p_{z,u} = (n_null + a0 m_{z,k}) / (n + a0). A cell that only ever saw
  null background gets exactly p = 1 when the level's background is always null.
- Gaussian: Normal-inverse-Wishart prior NIW(mu0_{z,k}, kappa0, Psi0 = (nu0 - 4) S0_{z,k},
  nu0) with (mu0, S0) the level's pooled mean and covariance of class z's non-null
  triplets, so that E[Sigma] = S0 a priori. With c non-null triplets, sums s1 = sum v and
  s2 = sum v v^T:
      kappa_n = kappa0 + c,  mu_n = (kappa0 mu0 + s1) / kappa_n,
      Psi_n = Psi0 + s2 + kappa0 mu0 mu0^T - kappa_n mu_n mu_n^T,  nu_n = nu0 + c,
  and the plug-in model uses mu = mu_n, Sigma = E[Sigma | data] = Psi_n / (nu_n - 4).

Recognition (``WeakModels.recognise``) of a foveal sample {(u_k, v_k)}, k = h..5:

    ln L(z) = sum_k ln p(v_k | z, u_k),   q(z | v, u) = softmax_z(ln p(z | u_h) + ln L(z)),

the sum over the finest cells that some class explains together (``recognise``).

The file format is one ``.npz`` (no pickles): the arrays below plus ``meta``, a JSON string
with the format version, the config hash, the training seed and the frame count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared import geometry as geo
from shared.world import CLASSES

FORMAT_VERSION = 1
# Config keys that do not change what a model learns (where it is kept, how it is tested).
_HASH_EXCLUDE = {"model_path", "test_frames", "test_seed"}


def config_hash(cfg: Any, frames: int | None = None, seed: int | None = None) -> str:
    """sha256 (16 hex) of everything that shapes a trained model: format version, vision
    training keys (with frames/seed as used), physics and opponent sections but the
    physics seed (training seeds its play itself, from vision.train_seed: a game played
    under another seed must not retrain the model). ``cfg`` is a shared.config.Config."""
    vision = {k: v for k, v in dataclasses.asdict(cfg.vision).items() if k not in _HASH_EXCLUDE}
    physics = dataclasses.asdict(cfg.physics)
    del physics["seed"]
    vision["train_frames"] = cfg.vision.train_frames if frames is None else frames
    vision["train_seed"] = cfg.vision.train_seed if seed is None else seed
    blob = {
        "format": FORMAT_VERSION,
        "vision": vision,
        "physics": physics,
        "opponent": dataclasses.asdict(cfg.opponent),
    }
    text = json.dumps(blob, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


N_CLASSES = len(CLASSES)
DIM = 3  # (H, V, D)
N_CELLS = geo.n_cells()
# Flat index of the first cell of level k: LEVEL_OFFSET[k] (index 0 unused).
LEVEL_OFFSET = np.zeros(geo.N_LEVELS + 2, dtype=np.int64)
LEVEL_OFFSET[2:] = np.cumsum([geo.n_cells(k) for k in range(1, geo.N_LEVELS + 1)])
LEVEL_COLS = np.array([0] + [geo.level_shape(k)[1] for k in range(1, geo.N_LEVELS + 1)])
# Added to every covariance: keeps Sigma positive definite when a class's triplets are
# degenerate at a level (an edge that only ever moves along one axis), far below any
# coefficient the renderer makes (8-bit grey steps give |v| >= 1/255 / 2).
_OFFSET = LEVEL_OFFSET.tolist()  # plain ints: a sample's indices cost no numpy calls
_COLS = LEVEL_COLS.tolist()
COV_JITTER = 1e-8
LOG_2PI = math.log(2.0 * math.pi)
SMALL_BATCH = 16  # up to this many triplets, likelihoods are computed without masking


def flat_index(cells: np.ndarray) -> np.ndarray:
    """Flat model index of cells given as rows (k, row, col): offset_k + row * cols_k + col."""
    cells = np.asarray(cells, dtype=np.int64)
    k = cells[..., 0]
    return LEVEL_OFFSET[k] + cells[..., 1] * LEVEL_COLS[k] + cells[..., 2]


def level_slice(k: int) -> slice:
    """The flat indices of level k's cells (row-major, as shared.geometry.cell_index)."""
    return slice(int(LEVEL_OFFSET[k]), int(LEVEL_OFFSET[k + 1]))


def is_null(v: np.ndarray, eps: float) -> np.ndarray:
    """A triplet is null when max_i |v_i| <= eps (shape (..., 3) -> (...))."""
    return np.max(np.abs(v), axis=-1) <= eps


# --- sufficient statistics --------------------------------------------------------------


@dataclass
class Stats:
    """Counts and moments per (cell, class): n, n_null, s1 = sum v, s2 = sum v v^T."""

    eps: float
    n: np.ndarray = field(default_factory=lambda: np.zeros((N_CELLS, N_CLASSES)))
    n_null: np.ndarray = field(default_factory=lambda: np.zeros((N_CELLS, N_CLASSES)))
    s1: np.ndarray = field(default_factory=lambda: np.zeros((N_CELLS, N_CLASSES, DIM)))
    s2: np.ndarray = field(default_factory=lambda: np.zeros((N_CELLS, N_CLASSES, DIM, DIM)))
    frames: int = 0

    def add(self, index: np.ndarray, z: np.ndarray, v: np.ndarray) -> None:
        """Add triplets v (N, 3) seen at flat cells ``index`` (N,) with labels z (N,)."""
        size = N_CELLS * N_CLASSES
        key = np.asarray(index, dtype=np.int64) * N_CLASSES + np.asarray(z, dtype=np.int64)
        v = np.asarray(v, dtype=np.float64)
        count = np.bincount(key, minlength=size).reshape(N_CELLS, N_CLASSES)
        live = ~is_null(v, self.eps)  # only non-null triplets enter the moments: few of them
        key_live, v_live = key[live], v[live]
        live_count = np.bincount(key_live, minlength=size).reshape(N_CELLS, N_CLASSES)
        self.n += count
        self.n_null += count - live_count
        s1 = self.s1.reshape(size, DIM)
        s2 = self.s2.reshape(size, DIM * DIM)
        for i in range(DIM):
            s1[:, i] += np.bincount(key_live, v_live[:, i], minlength=size)
            for j in range(i, DIM):
                sij = np.bincount(key_live, v_live[:, i] * v_live[:, j], minlength=size)
                s2[:, i * DIM + j] += sij
                if j != i:
                    s2[:, j * DIM + i] += sij

    def add_frame(self, triplets: np.ndarray, labels: np.ndarray) -> None:
        """Add one frame: triplets (10912, 3) and labels (10912,) in flat cell order."""
        self.add(np.arange(N_CELLS), labels, triplets)
        self.frames += 1


# --- the models -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Shrinkage:
    """Prior strengths: a0 (Beta pseudo-counts), kappa0 (mean), nu0 (> 4, covariance);
    floor and neighbourhood smoothing weight of the class prior p(z | u)."""

    null_strength: float = 2.0
    mean_strength: float = 1.0
    cov_strength: float = 6.0
    class_floor: float = 1e-12
    class_smoothing: float = 1.0


def _pooled_gaussian(n_live: float, s1: np.ndarray, s2: np.ndarray) -> tuple | None:
    """(mean, covariance) of pooled moments, or None with fewer than DIM + 1 triplets."""
    if n_live < DIM + 1:
        return None
    mean = s1 / n_live
    cov = s2 / n_live - np.outer(mean, mean)
    return mean, cov + COV_JITTER * np.eye(DIM)


def _level_priors(stats: Stats, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Level k's hyper-parameters per class: null mean m (4,), mu0 (4, 3), S0 (4, 3, 3).

    A class with too few non-null triplets at the level borrows the level's pooled
    statistics over all classes, and failing that a unit-free small isotropic one.
    """
    sl = level_slice(k)
    n = stats.n[sl].sum(axis=0)
    n_null = stats.n_null[sl].sum(axis=0)
    s1 = stats.s1[sl].sum(axis=0)
    s2 = stats.s2[sl].sum(axis=0)
    live = n - n_null
    m = np.where(n > 0, n_null / np.maximum(n, 1.0), 0.5)
    everything = _pooled_gaussian(live.sum(), s1.sum(axis=0), s2.sum(axis=0))
    fallback = everything or (np.zeros(DIM), 1e-4 * np.eye(DIM))
    mu0 = np.empty((N_CLASSES, DIM))
    cov0 = np.empty((N_CLASSES, DIM, DIM))
    for z in range(N_CLASSES):
        mu0[z], cov0[z] = _pooled_gaussian(live[z], s1[z], s2[z]) or fallback
    return m, mu0, cov0


def fit(stats: Stats, shrink: Shrinkage, meta: dict[str, Any] | None = None) -> WeakModels:
    """The shrunk per-(cell, class) models of the module doc from training statistics."""
    if shrink.cov_strength <= DIM + 1:
        raise ValueError("cov_strength nu0 must exceed 4 so that E[Sigma] exists")
    p_null = np.empty((N_CELLS, N_CLASSES))
    mu = np.empty((N_CELLS, N_CLASSES, DIM))
    cov = np.empty((N_CELLS, N_CLASSES, DIM, DIM))
    a0, kappa0, nu0 = shrink.null_strength, shrink.mean_strength, shrink.cov_strength
    for k in range(1, geo.N_LEVELS + 1):
        sl = level_slice(k)
        m, mu0, cov0 = _level_priors(stats, k)
        n, n_null = stats.n[sl], stats.n_null[sl]
        # With a0 = 0 and no data the posterior mean is undefined: take the pool's m.
        p_null[sl] = np.where(n + a0 > 0, (n_null + a0 * m) / np.maximum(n + a0, 1e-300), m)
        live = (n - n_null)[..., None]
        kappa_n = kappa0 + live
        mu_n = (kappa0 * mu0 + stats.s1[sl]) / kappa_n
        psi_n = (
            (nu0 - DIM - 1) * cov0
            + stats.s2[sl]
            + kappa0 * np.einsum("zi,zj->zij", mu0, mu0)
            - kappa_n[..., None] * np.einsum("uzi,uzj->uzij", mu_n, mu_n)
        )
        mu[sl] = mu_n
        cov[sl] = psi_n / (nu0 + live[..., None] - DIM - 1)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + COV_JITTER * np.eye(DIM)
    prior = class_prior(stats.n, shrink.class_smoothing, shrink.class_floor)
    info = {"frames": stats.frames, "null_eps": stats.eps, **(meta or {})}
    info["shrinkage"] = {
        "null_strength": a0,
        "mean_strength": kappa0,
        "cov_strength": nu0,
        "class_floor": shrink.class_floor,
        "class_smoothing": shrink.class_smoothing,
    }
    return WeakModels(
        class_prior=prior,
        p_null=p_null,
        mu=mu,
        cov=cov,
        counts=stats.n.copy(),
        null_counts=stats.n_null.copy(),
        meta=info,
    )


def _neighbour_mean(grid: np.ndarray) -> np.ndarray:
    """Mean of a (rows, cols, C) grid over each cell's 3 x 3 neighbourhood inside the grid."""
    rows, cols = grid.shape[:2]
    padded = np.pad(grid, ((1, 1), (1, 1), (0, 0)))
    inside = np.pad(np.ones((rows, cols, 1)), ((1, 1), (1, 1), (0, 0)))
    total = np.zeros_like(grid, dtype=np.float64)
    n = np.zeros((rows, cols, 1))
    for dr in range(3):
        for dc in range(3):
            total += padded[dr : dr + rows, dc : dc + cols]
            n += inside[dr : dr + rows, dc : dc + cols]
    return total / n


def class_prior(counts: np.ndarray, smoothing: float, floor: float) -> np.ndarray:
    """p(z | u) proportional to n_z(u) + s nbar e^-nbar (nbar = nbar_z(u)), floored, normalised.

    n_z(u) counts the frames with label z at u and nbar_z(u) is its mean over u's 3 x 3
    neighbourhood at the same level. If z were as frequent at u as next door, a count of
    zero would happen by chance with probability e^-nbar (Poisson): the pseudo-count
    s nbar e^-nbar keeps a class that was rare next door possible at u (the ball at a
    fine cell it happened never to visit), while a class seen often next door but never at
    u (a paddle beside its line, nbar in the thousands) is structurally absent and keeps the
    floor, so q(z | v, u) ~ 0 there.
    """
    smooth = np.empty_like(counts, dtype=np.float64)
    for k in range(1, geo.N_LEVELS + 1):
        sl = level_slice(k)
        grid = counts[sl].reshape(*geo.level_shape(k), counts.shape[1])
        nbar = _neighbour_mean(grid)
        smooth[sl] = (grid + smoothing * nbar * np.exp(-nbar)).reshape(-1, counts.shape[1])
    total = np.maximum(smooth.sum(axis=1, keepdims=True), 1e-300)
    prior = np.maximum(smooth / total, floor)
    return prior / prior.sum(axis=1, keepdims=True)


class WeakModels:
    """theta_{z,u} = (p_{z,u}, mu_{z,u}, Sigma_{z,u}) and p(z | u) for all cells and classes.

    Precomputes what recognition needs per (cell, class): ln p(z | u), ln p, ln (1 - p),
    the whitening W = L^-1 of Sigma = L L^T, and ln N's normaliser
    -3/2 ln 2 pi - sum_i ln L_ii, so a sample costs a few small array operations.
    """

    def __init__(
        self,
        class_prior: np.ndarray,
        p_null: np.ndarray,
        mu: np.ndarray,
        cov: np.ndarray,
        counts: np.ndarray,
        null_counts: np.ndarray,
        meta: dict[str, Any],
        confusion: dict[str, np.ndarray] | None = None,
    ) -> None:
        self.class_prior, self.p_null, self.mu, self.cov = class_prior, p_null, mu, cov
        self.counts, self.null_counts = counts, null_counts
        self.meta = dict(meta)
        self.eps = float(self.meta.get("null_eps", 1e-6))
        self.confusion = dict(confusion or {})
        with np.errstate(divide="ignore"):  # ln 0 = -inf: an impossible event stays so
            self.log_prior = np.log(class_prior)
            self.log_null = np.log(p_null)
            self.log_live = np.log1p(-p_null)
        chol = np.linalg.cholesky(cov)
        self.whiten = np.linalg.inv(chol)
        diag = np.diagonal(chol, axis1=-2, axis2=-1)
        self.log_norm = -0.5 * DIM * LOG_2PI - np.log(diag).sum(axis=-1)
        self._live_base = self.log_live + self.log_norm
        self._quad = self._quadratic_coefficients()

    def _quadratic_coefficients(self) -> np.ndarray:
        """A (cells, 4, 10) with ln[(1 - p) N(v; mu, Sigma)] = A . phi(v), where
        phi(v) = (1, v1, v2, v3, v1^2, v2^2, v3^2, v1 v2, v1 v3, v2 v3).

        With P = Sigma^-1 = W^T W, b = P mu, c = mu^T P mu: the log density is
        ln(1 - p) + ln N_0 - c / 2 + b . v - 1/2 sum_ij P_ij v_i v_j, so one sample's
        likelihoods are one small matrix product (expanded in float64, the cancellation
        costs ~1e-12 relative at these scales).
        """
        precision = np.einsum("...ki,...kj->...ij", self.whiten, self.whiten)
        b = np.einsum("...ij,...j->...i", precision, self.mu)
        c = np.einsum("...i,...i->...", b, self.mu)
        quad = np.empty((*self.mu.shape[:-1], 10))
        quad[..., 0] = self._live_base - 0.5 * c
        quad[..., 1:4] = b
        quad[..., 4:7] = -0.5 * np.diagonal(precision, axis1=-2, axis2=-1)
        quad[..., 7] = -precision[..., 0, 1]
        quad[..., 8] = -precision[..., 0, 2]
        quad[..., 9] = -precision[..., 1, 2]
        return quad

    # --- likelihoods --------------------------------------------------------------------

    def mahalanobis2(self, index: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(v - mu)^T Sigma^-1 (v - mu) = |W (v - mu)|^2 per class: (N,) cells -> (N, 4)."""
        d = np.asarray(v, dtype=np.float64)[:, None, :] - self.mu[index]
        w = np.matmul(self.whiten[index], d[..., None])[..., 0]
        return np.einsum("nzi,nzi->nz", w, w)

    def loglik_cells(self, index: np.ndarray, v: np.ndarray) -> np.ndarray:
        """ln p(v_n | z, u_n) for triplets v (N, 3) at flat cells ``index`` (N,): (N, 4)."""
        index = np.asarray(index, dtype=np.int64)
        v = np.asarray(v, dtype=np.float64)
        null = np.abs(v).max(axis=-1) <= self.eps
        if index.size <= SMALL_BATCH:  # a foveal sample: one pass beats masking
            ll = np.matmul(self._quad[index], features(v)[:, :, None])[..., 0]
            return np.where(null[:, None], self.log_null[index], ll)
        # Many cells (a whole frame): most are null, so the Gaussians run on the rest only.
        ll = self.log_null[index]
        live = ~null
        quad = self._quad[index[live]]
        ll[live] = np.matmul(quad, features(v[live])[:, :, None])[..., 0]
        return ll

    def recognise(self, cells: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q(z | v, u) and ln L(z) = sum_k ln p(v_k | z, u_k) of one foveal sample.

        cells: rows (k, row, col), finest first (wavelets.foveal_sample); coeffs: the
        triplets. The prior is the finest cell's p(z | u_h).

        The sum runs over the finest cells that some class can explain together: from the
        first coarser cell on which every class's running sum is -inf, the rest are left
        out. Each cell's model is of its own label, and one z stands for all the sample's
        cells, so an empty fine cell beside a paddle whose coarser cells hold that paddle
        has no class at all (background never saw the paddle's edges, the paddle never an
        empty cell). Summed whole, such a sample would say nothing (q uniform) just where
        the ball meets a paddle; its own block still says what is in it.
        """
        index = [int(_OFFSET[k] + row * _COLS[k] + col) for k, row, col in cells.tolist()]
        running = np.cumsum(self.loglik_cells(index, coeffs), axis=0)
        explained = np.flatnonzero(np.isfinite(running).any(axis=1))
        loglik = running[explained[-1] if len(explained) else -1]
        return softmax(self.log_prior[index[0]] + loglik), loglik

    # --- file format --------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the .npz (arrays + JSON ``meta``) atomically: a temp file renamed."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format_version": FORMAT_VERSION, "classes": list(CLASSES), **self.meta}
        arrays = {
            "class_prior": self.class_prior,
            "p_null": self.p_null,
            "mu": self.mu,
            "cov": self.cov,
            "counts": self.counts,
            "null_counts": self.null_counts,
            "meta": np.array(json.dumps(meta)),
        }
        arrays.update({f"confusion_{k}": v for k, v in self.confusion.items()})
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> WeakModels:
        """Read a model file written by ``save`` (ValueError on another format version)."""
        with np.load(Path(path), allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta.get("format_version") != FORMAT_VERSION:
                raise ValueError(f"{path}: format version {meta.get('format_version')}")
            confusion = {
                key[len("confusion_") :]: f[key] for key in f.files if key.startswith("confusion_")
            }
            return cls(
                class_prior=f["class_prior"],
                p_null=f["p_null"],
                mu=f["mu"],
                cov=f["cov"],
                counts=f["counts"],
                null_counts=f["null_counts"],
                meta=meta,
                confusion=confusion,
            )


_FEATURE_I = np.array([0, 1, 2, 0, 0, 1])
_FEATURE_J = np.array([0, 1, 2, 1, 2, 2])


def features(v: np.ndarray) -> np.ndarray:
    """phi(v) = (1, v1, v2, v3, v1^2, v2^2, v3^2, v1 v2, v1 v3, v2 v3) per row: (N, 10)."""
    out = np.empty((v.shape[0], 10))
    out[:, 0] = 1.0
    out[:, 1:4] = v
    out[:, 4:] = v[:, _FEATURE_I] * v[:, _FEATURE_J]
    return out


def softmax(x: np.ndarray) -> np.ndarray:
    """softmax(x)_i = exp(x_i - max x) / sum_j exp(x_j - max x); uniform if all are -inf."""
    top = np.max(x)
    if not np.isfinite(top):
        return np.full(x.shape, 1.0 / x.shape[-1])
    e = np.exp(x - top)
    return e / e.sum()


def read_meta(path: str | Path) -> dict[str, Any] | None:
    """The ``meta`` of a model file without loading its arrays (None if unreadable)."""
    try:
        with np.load(Path(path), allow_pickle=False) as f:
            return json.loads(str(f["meta"]))
    except (OSError, KeyError, ValueError):
        return None
