"""Weak models: estimation from known statistics, shrinkage, recognition, file format."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from shared import geometry as geo
from shared.vision import model as vm

EPS = 1e-6
BALL, PLAYER = 1, 2
TRUE_MU = np.array([0.3, -0.2, 0.05])
TRUE_COV = np.array([[0.04, 0.01, 0.0], [0.01, 0.02, -0.004], [0.0, -0.004, 0.01]])
TRUE_P = 0.3


def _draw(rng: np.random.Generator, n: int, p: float, mu, cov) -> np.ndarray:
    """n triplets: null with probability p, else N(mu, cov)."""
    v = rng.multivariate_normal(mu, cov, size=n)
    v[rng.random(n) < p] = 0.0
    return v


def _background_everywhere(stats: vm.Stats, frames: int) -> None:
    """frames of all-background, all-null triplets at every cell."""
    cells = np.arange(vm.N_CELLS)
    for _ in range(frames):
        stats.add(cells, np.zeros(vm.N_CELLS, dtype=int), np.zeros((vm.N_CELLS, 3)))
        stats.frames += 1


@pytest.fixture(scope="module")
def synthetic() -> tuple[vm.WeakModels, int]:
    """Level-3 cell u with many ball triplets of known (p, mu, Sigma), the rest background."""
    rng = np.random.default_rng(0)
    stats = vm.Stats(eps=EPS)
    _background_everywhere(stats, 3)
    u = int(vm.flat_index(np.array([3, 5, 9])))
    n = 40_000
    v = _draw(rng, n, TRUE_P, TRUE_MU, TRUE_COV)
    stats.add(np.full(n, u), np.full(n, BALL), v)
    model = vm.fit(stats, vm.Shrinkage(null_strength=2, mean_strength=1, cov_strength=6))
    return model, u


def test_training_recovers_known_p_mu_sigma(synthetic) -> None:
    model, u = synthetic
    assert model.p_null[u, BALL] == pytest.approx(TRUE_P, abs=0.01)
    np.testing.assert_allclose(model.mu[u, BALL], TRUE_MU, atol=0.004)
    np.testing.assert_allclose(model.cov[u, BALL], TRUE_COV, atol=0.0015)


def test_background_only_cells_keep_exactly_the_data_null_rate(synthetic) -> None:
    model, _ = synthetic
    # Cells outside u's 3 x 3 neighbourhood at level 3 (the prior smooths over it).
    near = [
        int(vm.flat_index(np.array([3, 5 + dr, 9 + dc]))) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
    ]
    others = np.setdiff1d(np.arange(vm.N_CELLS), near)
    # Background was null in every frame at every cell: p = 1 exactly, not shrunk.
    assert np.all(model.p_null[:, 0] == 1.0)
    # The ball never appeared at the other cells: its presence prior is the floor.
    assert np.all(model.class_prior[others, BALL] < 1e-11)
    assert np.all(model.class_prior[others, PLAYER] < 1e-11)


def test_rare_cells_shrink_toward_the_level_pool() -> None:
    """One ball triplet at a cell: mu_n = (kappa0 mu0 + v) / (kappa0 + 1), p toward m."""
    rng = np.random.default_rng(1)
    stats = vm.Stats(eps=EPS)
    pool = int(vm.flat_index(np.array([2, 3, 3])))
    rare = int(vm.flat_index(np.array([2, 20, 40])))
    v_pool = _draw(rng, 5000, 0.5, TRUE_MU, TRUE_COV)
    stats.add(np.full(5000, pool), np.full(5000, BALL), v_pool)
    v_rare = np.array([[1.0, 1.0, 1.0]])
    stats.add(np.array([rare]), np.array([BALL]), v_rare)
    kappa0, a0 = 2.0, 4.0
    model = vm.fit(stats, vm.Shrinkage(null_strength=a0, mean_strength=kappa0, cov_strength=6))
    live = ~vm.is_null(np.vstack([v_pool, v_rare]), EPS)
    all_v = np.vstack([v_pool, v_rare])[live]
    mu0 = all_v.mean(axis=0)
    np.testing.assert_allclose(model.mu[rare, BALL], (kappa0 * mu0 + v_rare[0]) / (kappa0 + 1))
    m = (~live).sum() / live.size  # the level's pooled null fraction of the ball
    assert model.p_null[rare, BALL] == pytest.approx((0 + a0 * m) / (1 + a0))
    eigen = np.linalg.eigvalsh(model.cov[rare, BALL])
    assert eigen.min() > 0  # a single triplet still gets a proper covariance


def _slow_loglik(model: vm.WeakModels, cells, coeffs) -> np.ndarray:
    """sum_k ln p(v_k | z, u_k) by loops and scipy (the definition, slowly)."""
    out = np.zeros(4)
    for (k, row, col), v in zip(cells, coeffs, strict=True):
        u = int(vm.flat_index(np.array([k, row, col])))
        for z in range(4):
            p = model.p_null[u, z]
            if max(abs(x) for x in v) <= model.eps:
                out[z] += math.log(p) if p > 0 else -math.inf
            else:
                dens = multivariate_normal.logpdf(v, model.mu[u, z], model.cov[u, z])
                out[z] += (math.log1p(-p) if p < 1 else -math.inf) + dens
    return out


def _random_model() -> vm.WeakModels:
    """Statistics with every class at every level, so all four models are non-trivial."""
    rng = np.random.default_rng(5)
    stats = vm.Stats(eps=EPS)
    n = 60_000
    index = rng.integers(0, vm.N_CELLS, n)
    z = rng.integers(0, 4, n)
    v = rng.normal(0, 0.3, (n, 3)) + z[:, None] * 0.2
    v[rng.random(n) < 0.4] = 0.0
    stats.add(index, z, v)
    return vm.fit(stats, vm.Shrinkage())


def test_recognition_equals_a_direct_evaluation() -> None:
    model = _random_model()
    rng = np.random.default_rng(9)
    for trial in range(40):
        nx, ny = rng.uniform(-1, 1, 2)
        acuity = 1 + trial % 5
        cells = geo.foveal_cell_array(nx, ny, acuity)
        coeffs = rng.normal(0, 0.4, (len(cells), 3))
        coeffs[rng.random(len(cells)) < 0.3] = 0.0
        q, loglik = model.recognise(cells, coeffs)
        slow = _slow_loglik(model, cells.tolist(), coeffs)
        np.testing.assert_allclose(loglik, slow, rtol=1e-9, atol=1e-8)
        u = int(vm.flat_index(cells[0]))
        logits = np.log(model.class_prior[u]) + slow
        expected = np.exp(logits - logits.max())
        np.testing.assert_allclose(q, expected / expected.sum(), rtol=1e-8, atol=1e-12)
        # The frame-wide path gives the same per-cell likelihoods.
        index = vm.flat_index(np.tile(cells, (5, 1)))
        many = model.loglik_cells(index, np.tile(coeffs, (5, 1)))
        np.testing.assert_allclose(many[: len(cells)].sum(axis=0), slow, rtol=1e-9, atol=1e-8)


def test_impossible_class_gets_no_posterior() -> None:
    """A paddle never seen under the fovea gets q ~ 0 there, even on paddle-like triplets."""
    rng = np.random.default_rng(2)
    stats = vm.Stats(eps=EPS)
    _background_everywhere(stats, 3)
    cells = geo.foveal_cell_array(0.9, -0.9, 1)
    index = vm.flat_index(cells)
    for u in index:  # the ball, often, under the fovea
        v = _draw(rng, 200, 0.3, TRUE_MU, TRUE_COV)
        stats.add(np.full(200, u), np.full(200, BALL), v)
    elsewhere = int(vm.flat_index(np.array([1, 10, 10])))  # the player, somewhere else
    stats.add(
        np.full(200, elsewhere), np.full(200, PLAYER), _draw(rng, 200, 0.3, -TRUE_MU, TRUE_COV)
    )
    model = vm.fit(stats, vm.Shrinkage())
    q, loglik = model.recognise(cells, np.tile(-TRUE_MU, (5, 1)))  # looks like the player
    assert q[PLAYER] < 1e-6 and q[3] < 1e-6
    assert q[BALL] > 0.999
    assert np.isfinite(q).all() and q.sum() == pytest.approx(1.0)
    assert loglik[0] == -math.inf  # background never shows a non-null triplet


def test_file_round_trip_keeps_arrays_and_metadata(tmp_path: Path, synthetic) -> None:
    model, _ = synthetic
    model.meta.update({"config_hash": "abc123", "train_seed": 4})
    model.confusion = {"level": np.arange(80).reshape(5, 4, 4)}
    path = model.save(tmp_path / "sub" / "m.npz")
    meta = vm.read_meta(path)
    assert meta["format_version"] == vm.FORMAT_VERSION
    assert meta["config_hash"] == "abc123" and meta["train_seed"] == 4
    assert meta["frames"] == 3 and meta["classes"][1] == "ball"
    back = vm.WeakModels.load(path)
    for name in ("class_prior", "p_null", "mu", "cov", "counts", "null_counts"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    np.testing.assert_array_equal(back.confusion["level"], model.confusion["level"])
    assert vm.read_meta(tmp_path / "missing.npz") is None


def test_flat_index_follows_level_order() -> None:
    assert vm.flat_index(np.array([1, 0, 0])) == 0
    assert vm.flat_index(np.array([2, 0, 0])) == geo.n_cells(1)
    assert vm.flat_index(np.array([5, 3, 7])) == vm.N_CELLS - 1
    assert vm.N_CELLS == 10912


def test_a_fine_cell_no_class_explains_with_its_coarser_cells_is_read_on_its_own() -> None:
    """An empty level-3 cell whose level-4 and 5 cells hold a paddle's edges (the ball's
    block beside a paddle): background never saw those edges and the paddle never an
    empty cell, so no class explains the whole sample. Its finest cell still says
    "background"; summed whole, every class was -inf and q came out uniform."""
    rng = np.random.default_rng(3)
    stats = vm.Stats(eps=EPS)
    _background_everywhere(stats, 3)
    cells = geo.foveal_cell_array(0.78, -0.06, 3)  # levels 3, 4, 5
    for u in vm.flat_index(cells):  # every object leaves edges in every cell, never null
        for z in (BALL, PLAYER, 3):
            stats.add(np.full(200, u), np.full(200, z), _draw(rng, 200, 0.0, TRUE_MU, TRUE_COV))
    model = vm.fit(stats, vm.Shrinkage())
    coeffs = np.zeros((len(cells), 3))
    coeffs[1:] = TRUE_MU  # the fine cell empty, the coarse ones the paddle's
    whole = model.loglik_cells(vm.flat_index(cells), coeffs).sum(axis=0)
    assert np.all(whole == -math.inf)  # no class explains the whole sample
    q, loglik = model.recognise(cells, coeffs)
    assert q[0] > 0.999  # background, from the fine cell
    assert np.isfinite(loglik[0])
    # A sample some class explains whole is summed whole, as before.
    coeffs[0] = TRUE_MU * 0.5
    _, loglik_live = model.recognise(cells, coeffs)
    np.testing.assert_allclose(
        loglik_live, model.loglik_cells(vm.flat_index(cells), coeffs).sum(axis=0)
    )
