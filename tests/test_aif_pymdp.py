"""Reference suite: our discrete engine against pymdp 1.x (the `peers` extra) in float64.

pymdp's one-step FPI (``run_factorized_fpi``: uniform start, all factors updated at once,
a fixed number of sweeps, exact for one factor) and its policy inference
(``update_posterior_policies``: neg_efe = sum_t H[q(o)] - E_q(s)[H[A]] + q(o) . C over the
factor-wise roll-out q(s_t+1) = B[:, :, u] q(s_t)) are what we compare with. Soft outcomes:
pymdp uses O . ln A, our ``soft="expected"``; our default ln(O . A) is checked on its own in
test_aif_discrete.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)  # before pymdp builds any array

import jax.numpy as jnp  # noqa: E402

pymdp_algos = pytest.importorskip("pymdp.algos")
pymdp_control = pytest.importorskip("pymdp.control")

from aifpong.bench.discrete import Model, random_model  # noqa: E402
from shared.aif import discrete as dm  # noqa: E402

# (num_states, num_obs, A_factor_list, num_controls)
SHAPES = {
    "1f1m": ([7], [5], [[0]], [3]),
    "1f3m": ([6], [4, 3, 5], [[0], [0], [0]], [4]),
    "2f": ([4, 5], [6, 3, 4], [[0, 1], [1], [0]], [3, 2]),
    "2f_pairs": ([6, 3], [5, 4], [[1, 0], [0, 1]], [2, 3]),
    "3f": ([3, 4, 5], [4, 6, 3, 5], [[0, 1, 2], [2, 0], [1], [1, 2]], [2, 2, 3]),
}


def _model(name: str, seed: int, horizon: int = 1) -> Model:
    ns, no, deps, nu = SHAPES[name]
    return random_model(np.random.default_rng(seed), ns, no, deps, nu, horizon=horizon)


def _soft(rng: np.random.Generator, n: int) -> np.ndarray:
    x = rng.gamma(0.5, size=n)
    return x / x.sum()


@functools.cache
def _fpi(deps: tuple[tuple[int, ...], ...]) -> Any:
    """pymdp's FPI jitted once per dependency structure (each shape compiles once)."""
    lists = [list(d) for d in deps]
    return jax.jit(lambda A, obs, D: pymdp_algos.run_factorized_fpi(A, obs, D, lists, 16))


@functools.cache
def _policy_inference(deps: tuple[tuple[int, ...], ...], nf: int, with_params: bool) -> Any:
    lists = [list(d) for d in deps]
    b_deps = [[f] for f in range(nf)]

    def run(pol: Any, qs: Any, A: Any, B: Any, C: Any, E: Any, gamma: Any, pA: Any, pB: Any) -> Any:
        return pymdp_control.update_posterior_policies(
            pol, qs, A, B, C, E, pA, pB, lists, b_deps, gamma=gamma,
            use_param_info_gain=with_params,
        )  # fmt: skip

    return jax.jit(run)


def _key(m: Model) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(d) for d in m.A_factor_list)


def _pymdp_qs(m: Model, obs: list[np.ndarray]) -> list[np.ndarray]:
    qs = _fpi(_key(m))(
        [jnp.asarray(a) for a in m.A], [jnp.asarray(o) for o in obs], [jnp.asarray(d) for d in m.D]
    )
    return [np.asarray(q) for q in qs]


def _pymdp_policies(
    m: Model,
    qs: list[np.ndarray],
    E: np.ndarray,
    gamma: float,
    pA: list[np.ndarray] | None,
    pB: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    with_params = pA is not None or pB is not None
    q_pi, neg_efe = _policy_inference(_key(m), len(m.B), with_params)(
        jnp.asarray(m.policies),
        [jnp.asarray(q) for q in qs],
        [jnp.asarray(a) for a in m.A],
        [jnp.asarray(b) for b in m.B],
        [jnp.asarray(c) for c in m.C],
        jnp.asarray(E),
        gamma,
        None if pA is None else [jnp.asarray(x) for x in pA],
        None if pB is None else [jnp.asarray(x) for x in pB],
    )
    return np.asarray(q_pi), np.asarray(neg_efe)


def _one_hot(o: int, n: int) -> np.ndarray:
    v = np.zeros(n)
    v[o] = 1.0
    return v


@pytest.mark.parametrize("name", list(SHAPES))
@pytest.mark.parametrize("soft", [False, True])
def test_posteriors_match_pymdp(name: str, soft: bool) -> None:
    worst = 0.0
    for seed in range(3):
        m = _model(name, seed)
        rng = np.random.default_rng(100 + seed)
        if soft:
            obs = [_soft(rng, a.shape[0]) for a in m.A]
        else:
            obs = [_one_hot(o, a.shape[0]) for o, a in zip(m.obs, m.A, strict=True)]
        ref = _pymdp_qs(m, obs)
        lik = dm.DenseLikelihood(m.A, m.A_factor_list)
        # The first call runs the generic loop, later ones the fused tables: both must agree.
        for _ in range(2):
            ours = dm.infer_states(lik, obs if soft else m.obs, m.D, 16, soft="expected").qs
            diffs = [float(np.max(np.abs(a - b))) for a, b in zip(ours, ref, strict=True)]
            worst = max(worst, *diffs)
    # One factor is exact Bayes; several run the same fixed-point scheme.
    assert worst < (1e-6 if len(m.D) == 1 else 1e-4), worst


@pytest.mark.parametrize("name", list(SHAPES))
@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_G_is_minus_pymdp_neg_efe(name: str, horizon: int) -> None:
    if horizon == 3 and name in ("3f", "2f_pairs"):
        horizon = 2  # 12^3 policies would only slow the suite down
    for seed in range(2):
        m = _model(name, seed, horizon)
        qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
        E = np.random.default_rng(seed).dirichlet(np.ones(len(m.policies)))
        lik = dm.DenseLikelihood(m.A, m.A_factor_list)
        policies = dm.Policies(m.policies)
        gamma = 4.0
        q_pi_ref, neg_efe = _pymdp_policies(m, qs, E, gamma, None)
        # First call per modality, later ones through the joint prediction table.
        for _ in range(2):
            G = dm.expected_free_energy(lik, m.B, m.C, qs, policies)
            assert np.max(np.abs(G + neg_efe)) < 1e-6
        q_pi = dm.policy_posterior(G, gamma=gamma, E=E)
        assert np.max(np.abs(q_pi - q_pi_ref)) < 1e-6
        num_controls = [b.shape[2] for b in m.B]
        ref_marg = pymdp_control.get_marginals(
            jnp.asarray(q_pi_ref), jnp.asarray(m.policies), num_controls
        )
        marg = dm.action_marginals(q_pi, m.policies, num_controls)
        for ours, ref in zip(marg, ref_marg, strict=True):
            assert np.max(np.abs(ours - np.asarray(ref))) < 1e-6


@pytest.mark.parametrize("name", ["1f3m", "2f", "3f"])
@pytest.mark.parametrize("counts", ["a", "b", "ab"])
def test_novelty_matches_pymdp_param_info_gain(name: str, counts: str) -> None:
    m = _model(name, 7, horizon=2 if name != "3f" else 1)
    rng = np.random.default_rng(7)
    pA = [rng.gamma(2.0, size=a.shape) + 0.1 for a in m.A] if "a" in counts else None
    pB = [rng.gamma(2.0, size=b.shape) + 0.1 for b in m.B] if "b" in counts else None
    if pA is not None:
        m.A = [dm.dirichlet_mean(x) for x in pA]
    if pB is not None:
        m.B = [dm.dirichlet_mean(x) for x in pB]
    qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
    G = dm.expected_free_energy(
        m.A, m.B, m.C, qs, m.policies, A_factor_list=m.A_factor_list, a=pA, b=pB
    )
    E = np.ones(len(m.policies)) / len(m.policies)
    _, neg_efe = _pymdp_policies(m, qs, E, 1.0, pA, pB)
    assert np.max(np.abs(G + neg_efe)) < 1e-6


def test_unnormalised_C_shifts_G_by_a_constant() -> None:
    """pymdp's utility q(o) . C against our risk: equal up to ln sum exp C per step."""
    m = _model("2f", 3, horizon=2)
    m.C = [c + 0.7 * (i + 1) for i, c in enumerate(m.C)]  # no longer log probabilities
    qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
    G = dm.expected_free_energy(m.A, m.B, m.C, qs, m.policies, A_factor_list=m.A_factor_list)
    _, neg_efe = _pymdp_policies(m, qs, np.ones(len(m.policies)), 1.0, None)
    shift = G + neg_efe
    assert np.ptp(shift) < 1e-9


def test_the_sizes_bench_times_pymdp_beside_ours() -> None:
    """With the peers extra each discrete_sizes row holds pymdp's time beside ours (two
    small rows here: the whole sweep is the bench's)."""
    from aifpong.bench import discrete as bench

    rows = bench.bench_sizes(repeats=1, number=1, models=bench.size_models()[:2])
    assert [row["states"] for row in rows] == [[3], [4]]
    for row in rows:
        assert isinstance(row["pymdp_us"], float) and row["pymdp_us"] > 0
        assert isinstance(row["ours_us"], float) and row["ours_us"] > 0
