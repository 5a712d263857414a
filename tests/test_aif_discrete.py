"""Unit tests of the discrete engine (shared/aif/discrete): hand computations and invariants."""

from __future__ import annotations

import numpy as np
import pytest

from aifpong.bench.discrete import random_model
from shared.aif import discrete as dm


def _rand_dist(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    x = rng.gamma(1.0, size=shape)
    return x / x.sum(axis=0, keepdims=True)


def test_one_factor_is_exact_bayes_by_hand() -> None:
    A = [np.array([[0.9, 0.2, 0.5], [0.1, 0.8, 0.5]])]
    D = [np.array([0.5, 0.3, 0.2])]
    post = dm.infer_states(A, [1], D)
    joint = A[0][1] * D[0]  # P(o = 1, s)
    assert np.allclose(post.qs[0], joint / joint.sum(), atol=1e-15)
    # At the exact posterior F = -ln P(o).
    assert abs(post.F + np.log(joint.sum())) < 1e-12


def test_soft_outcome_is_ln_O_dot_A() -> None:
    rng = np.random.default_rng(0)
    A = [_rand_dist(rng, (4, 6))]
    D = [_rand_dist(rng, (6,))]
    O = np.array([0.1, 0.6, 0.3, 0.0])  # noqa: E741
    post = dm.infer_states(A, [O], D)
    joint = (O @ A[0]) * D[0]
    assert np.allclose(post.qs[0], joint / joint.sum(), atol=1e-14)
    assert abs(post.F + np.log(joint.sum())) < 1e-12
    # pymdp's rule O . ln A, on request.
    expected = dm.infer_states(A, [O], D, soft="expected").qs[0]
    ref = np.exp(O @ np.log(A[0])) * D[0]
    assert np.allclose(expected, ref / ref.sum(), atol=1e-14)


@pytest.mark.parametrize("soft", ["marginal", "expected"])
def test_one_hot_soft_outcome_equals_index(soft: str) -> None:
    m = random_model(np.random.default_rng(1), [4, 5], [3, 6], [[0, 1], [1]], [2, 2])
    one_hot = [np.eye(a.shape[0])[o] for o, a in zip(m.obs, m.A, strict=True)]
    a = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list, soft=soft)
    b = dm.infer_states(m.A, one_hot, m.D, A_factor_list=m.A_factor_list, soft=soft)
    for x, y in zip(a.qs, b.qs, strict=True):
        assert np.allclose(x, y, atol=1e-15)


@pytest.mark.parametrize(
    "shape",
    [
        ([3, 4, 5], [4, 5, 3], [[0, 1, 2], [1, 2], [0]]),
        ([4, 6], [3, 5, 2], [[1, 0], [0], [0, 1]]),  # two factors: the block-matrix sweeps
    ],
)
def test_sequential_sweeps_never_increase_F_and_fused_equals_generic(shape: tuple) -> None:
    ns, no, deps = shape
    m = random_model(np.random.default_rng(2), ns, no, deps, [2] * len(ns))
    seq = dm.infer_states(
        m.A, m.obs, m.D, 30, A_factor_list=m.A_factor_list, schedule="sequential", trace=True
    )
    assert seq.F_trace is not None
    assert np.all(np.diff(seq.F_trace) <= 1e-12)
    # The fused parallel sweeps and the protocol loop (trace forces it) agree, F included.
    lik = dm.DenseLikelihood(m.A, m.A_factor_list)
    loop = dm.infer_states(lik, m.obs, m.D, 16)  # first use: the generic loop
    fused = dm.infer_states(lik, m.obs, m.D, 16)  # then the tables
    assert lik._fused not in (None, False)
    rng = np.random.default_rng(8)
    soft_obs = [_rand_dist(rng, (a.shape[0],)) for a in m.A]
    for rule in ("marginal", "expected"):
        fresh = dm.DenseLikelihood(m.A, m.A_factor_list)
        ref = dm.infer_states(fresh, soft_obs, m.D, 16, soft=rule)
        got = dm.infer_states(lik, soft_obs, m.D, 16, soft=rule)
        for x, y in zip(ref.qs, got.qs, strict=True):
            assert np.allclose(x, y, atol=1e-13)
        assert abs(ref.F - got.F) < 1e-10
    for x, y in zip(fused.qs, loop.qs, strict=True):
        assert np.allclose(x, y, atol=1e-13)
    assert abs(fused.F - loop.F) < 1e-10
    # Both schemes head to a fixed point of the same equations.
    par = dm.infer_states(m.A, m.obs, m.D, 400, A_factor_list=m.A_factor_list, trace=True)
    assert abs(par.F - seq.F) < 1e-6


def test_G_by_hand_one_factor_one_step() -> None:
    A = [np.array([[0.9, 0.2], [0.1, 0.8]])]
    B = [np.stack([np.eye(2), np.eye(2)[::-1]], axis=2)]  # stay, swap
    C = dm.normalise_C([np.array([2.0, 0.0])])
    qs = [np.array([0.7, 0.3])]
    G, terms = dm.expected_free_energy(A, B, C, qs, np.array([[[0]], [[1]]]), terms=True)
    for u, q_next in ((0, qs[0]), (1, qs[0][::-1])):
        qo = A[0] @ q_next
        risk = qo @ (np.log(qo) - C[0])
        ambiguity = q_next @ -(A[0] * np.log(A[0])).sum(axis=0)
        assert abs(terms["risk"][u] - risk) < 1e-14
        assert abs(G[u] - (risk + ambiguity)) < 1e-14


def test_policy_posterior_and_actions() -> None:
    G = np.array([1.0, 0.5, 3.0, 0.5])
    E = np.array([0.1, 0.2, 0.3, 0.4])
    q = dm.policy_posterior(G, gamma=2.0, E=E)
    ref = np.exp(np.log(E) - 2.0 * G)
    assert np.allclose(q, ref / ref.sum(), atol=1e-15)
    policies = dm.construct_policies([2, 2])
    marg = dm.action_marginals(q, policies, [2, 2])
    assert np.allclose(marg[0], [q[0] + q[1], q[2] + q[3]])
    assert np.allclose(marg[1], [q[0] + q[2], q[1] + q[3]])
    assert list(dm.select_action(marg)) == [int(np.argmax(marg[0])), int(np.argmax(marg[1]))]
    draws = [dm.select_action(marg, 4.0, np.random.default_rng(5)) for _ in range(3)]
    again = [dm.select_action(marg, 4.0, np.random.default_rng(5)) for _ in range(3)]
    assert all(np.array_equal(a, b) for a, b in zip(draws, again, strict=True))
    many = np.array([dm.select_action(marg, 4.0, r) for r in [np.random.default_rng(9)] * 4000])
    p = dm.softmax(4.0 * np.log(marg[0]))
    assert np.mean(many[:, 0] == 1) == pytest.approx(p[1], abs=0.03)
    with pytest.raises(ValueError):
        dm.select_action(marg, 4.0)


def test_dirichlet_updates_are_counts() -> None:
    rng = np.random.default_rng(3)
    a = [np.ones((3, 4, 2)), np.ones((2, 2))]
    qs = [_rand_dist(rng, (4,)), _rand_dist(rng, (2,))]
    new = dm.update_A(a, [2, np.array([0.25, 0.75])], qs, [[0, 1], [1]], lr=0.5)
    assert np.allclose(new[0] - a[0], 0.5 * np.eye(3)[2][:, None, None] * np.outer(*qs))
    assert np.allclose(new[1] - a[1], 0.5 * np.outer([0.25, 0.75], qs[1]))
    assert np.all(a[0] == 1.0)  # not modified in place
    b = [np.ones((4, 4, 3))]
    q_prev = [_rand_dist(rng, (4,))]
    new_b = dm.update_B(b, [qs[0]], q_prev, [1])
    assert np.allclose(new_b[0][:, :, 1] - 1.0, np.outer(qs[0], q_prev[0]))
    assert np.all(new_b[0][:, :, [0, 2]] == 1.0)
    # Inference with learnt A uses E[ln A] = psi(a) - psi(sum a).
    lik = dm.DenseLikelihood.from_dirichlet(new, [[0, 1], [1]])
    from scipy.special import digamma

    assert np.allclose(lik.log_A[1], digamma(new[1]) - digamma(new[1].sum(axis=0)))
    assert np.allclose(lik.A[1], new[1] / new[1].sum(axis=0))
    one = dm.DenseLikelihood.from_dirichlet([new[1]])
    post = dm.infer_states(one, [0], [np.ones(2) / 2]).qs[0]
    assert np.allclose(post, dm.softmax(one.log_A[0][0]), atol=1e-15)


def _box_model() -> tuple[dm.BoxLikelihood, dm.DenseLikelihood]:
    R = np.array(
        [
            [[0.7, 0.2, 0.1], [0.3, 0.6, 0.1]],  # acuity 0: one cell, vague
            [[0.8, 0.1, 0.1], [0.1, 0.85, 0.05]],  # acuity 1: 2 x 2 block
            [[0.6, 0.3, 0.1], [0.2, 0.5, 0.3]],  # acuity 2: 3 x 3 block
        ]
    )
    box = dm.BoxLikelihood((4, 5), [(0, 0), (0, 1), (-1, 1)], R)
    return box, dm.DenseLikelihood(box.to_dense(), box.factors, box.num_states)


@pytest.mark.parametrize("soft", ["marginal", "expected"])
def test_structured_box_likelihood_equals_dense(soft: str) -> None:
    box, dense = _box_model()
    rng = np.random.default_rng(4)
    n, _, K = box.num_states
    prior = [_rand_dist(rng, (n,)), _rand_dist(rng, (n,)), _rand_dist(rng, (K,))]
    for obs in ([7, 1], [_rand_dist(rng, (n,)), _rand_dist(rng, (3,))]):
        a = dm.infer_states(box, obs, prior, 12, soft=soft)  # type: ignore[arg-type]
        b = dm.infer_states(dense, obs, prior, 12, soft=soft, trace=True)  # type: ignore[arg-type]
        for x, y in zip(a.qs, b.qs, strict=True):
            assert np.allclose(x, y, atol=1e-12)
        assert abs(a.F - b.F) < 1e-10
    # EFE of saccades (l, k) with the target uncontrolled: identical too.
    B = [
        np.eye(n)[:, :, None],
        np.stack([np.eye(n)[:, [l] * n] for l in range(n)], axis=2),  # noqa: E741
        np.stack([np.eye(K)[:, [k] * K] for k in range(K)], axis=2),
    ]
    C = dm.normalise_C([np.zeros(n), np.array([0.0, 2.0, 0.0])])
    policies = dm.construct_policies([1, n, K])
    g_box = dm.expected_free_energy(box, B, C, prior, policies)
    g_dense = dm.expected_free_energy(dense, B, C, prior, policies)
    assert np.max(np.abs(g_box - g_dense)) < 1e-12


def test_dense_prediction_dedupes_without_changing_G() -> None:
    m = random_model(
        np.random.default_rng(6), [3, 4, 2], [3, 2, 4], [[0, 2], [1], [0, 1, 2]], [2, 3, 2], 2
    )
    qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
    lik = dm.DenseLikelihood(m.A, m.A_factor_list)
    G = dm.expected_free_energy(lik, m.B, m.C, qs, dm.Policies(m.policies))
    # Brute force: each policy rolled out and contracted on its own, densely.
    for p, pol in enumerate(m.policies):
        q = [x.copy() for x in qs]
        g = 0.0
        for t in range(pol.shape[0]):
            q = [m.B[f][:, :, pol[t, f]] @ q[f] for f in range(3)]
            for A, deps, c in zip(m.A, m.A_factor_list, m.C, strict=True):
                joint = q[deps[0]]
                for f in deps[1:]:
                    joint = np.multiply.outer(joint, q[f])
                qo = np.tensordot(A, joint, axes=len(deps))
                H = -(A * np.log(A)).sum(axis=0)
                g += qo @ (np.log(qo) - c) + np.sum(H * joint)
        assert abs(G[p] - g) < 1e-12


def test_transitions_as_sparse_operators_give_the_same_G() -> None:
    """B[f] as one scipy operator per action (sparse matrices, or a LinearOperator) rolls out
    exactly as the dense (n, n, n_u) array: G agrees to 1e-12."""
    from scipy import sparse
    from scipy.sparse.linalg import aslinearoperator

    m = random_model(
        np.random.default_rng(7), [5, 4, 3], [3, 2, 4], [[0, 2], [1], [0, 1, 2]], [2, 3, 2], 3
    )
    qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
    dense = dm.expected_free_energy(m.A, m.B, m.C, qs, m.policies, A_factor_list=m.A_factor_list)
    as_ops = [
        [sparse.csr_matrix(m.B[0][:, :, u]) for u in range(2)],
        m.B[1],
        [aslinearoperator(m.B[2][:, :, u]) for u in range(2)],
    ]
    G = dm.expected_free_energy(m.A, as_ops, m.C, qs, m.policies, A_factor_list=m.A_factor_list)
    assert np.abs(G - dense).max() < 1e-12


def test_readme_discrete_example_runs() -> None:
    """The Discrete section's example in shared/aif/README.md runs as written."""
    from pathlib import Path

    text = (Path(__file__).parents[1] / "shared" / "aif" / "README.md").read_text()
    section = text.split("## Discrete", 1)[1].split("\n## ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["G"].shape == (4,)
    assert abs(scope["q_pi"].sum() - 1.0) < 1e-12
