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


# The engine's outputs on the fixed models of _pinned_outputs as computed before the fast
# paths of issue #23 (values to 17 digits): level 4 (intero) and every other user must see
# the same numbers whichever path a call takes.
PINNED = {
    "1f_qs": (
        "0.00468111280351043 0.6390014760983731 0.34577379794801566 0.00032027546433275255 "
        "0.010223337685767985"
    ),
    "1f_F": "2.6656052683980405",
    "1f_soft_qs": (
        "0.04646465788016744 0.4136739708496691 0.2680254910408832 0.054725568447102226 "
        "0.21711031178217804"
    ),
    "1f_risk": (
        "2.0526621824222593 1.8439909153900744 1.6670929847873692 2.3666393273808684 "
        "2.5942754270317394 2.3789065909875635 2.1871001980017715 2.208177233812496 "
        "1.9620852536829143"
    ),
    "1f_G": (
        "5.63709766117586 5.383457584371891 5.184726499475015 6.073750411632142 "
        "6.3666911983059435 6.131090147977262 5.8776320621794 5.907460458103847 "
        "5.634405495001725"
    ),
    "2f_qs": (
        "0.05147595024151889 0.40171718465125544 0.033743555742095754 0.5130633093651299 "
        "0.1183874627468577 0.3080122691462508 0.01692244017088815 0.44944742779155267 "
        "0.10723040014445068"
    ),
    "2f_F": "4.619958842823916",
    "2f_soft_marginal_qs": (
        "0.07279678895679018 0.5342858408112201 0.026797495509612235 0.3661198747223775 "
        "0.03978127168000615 0.45638718087521374 0.1857530691373454 0.07619189145601057 "
        "0.2418865868514242"
    ),
    "2f_soft_expected_qs": (
        "0.08125477335398748 0.5312894288410003 0.02963232120047016 0.35782347660454206 "
        "0.05744438625677602 0.1512731077279757 0.20380127888387867 0.14269072178167272 "
        "0.44479050534969683"
    ),
    "2f_sequential_qs": (
        "0.05147592795879377 0.4017172456108232 0.033743552422575644 0.5130632740078074 "
        "0.11838747020143142 0.30801227486099236 0.016922428349895585 0.4494474741164032 "
        "0.10723035247127748"
    ),
    "2f_G": (
        "10.130523504394395 10.113401815615788 10.130993903458549 10.116394453708569 "
        "10.118816690174638 10.125603209100731 10.07014107293561 10.072544384712227 "
        "10.076463860255124 10.075317814149123 10.071785454538547 10.080026476331 "
        "10.157035458416011 10.139283692975624 10.130222599502805 10.118044690945233 "
        "10.096686885453192 10.098034293218198 10.102271408839597 10.102806823685228 "
        "10.0848245241842 10.082555358714952 10.055189715056121 10.060778203086212 "
        "10.130558261584799 10.107972962884508 10.102464171225282 10.088345095779555 "
        "10.09642659150268 10.097393358221767 10.081460489909787 10.079089135021203 "
        "10.061759201288321 10.059750089148679 10.060339535082544 10.065171380431941"
    ),
    "2f_novelty_G": (
        "7.767893622851075 7.902374653077708 7.840899687448689 7.9672627525156905 "
        "7.798231327503895 7.928647656924847 7.874157975833863 8.065093007661893 "
        "7.948588310261265 8.128423219864882 7.9049517389299 8.090453393253258 "
        "7.743911785737726 7.878393998131465 7.862082817377883 7.992399310720628 "
        "7.918907367504476 8.052658498861533 7.83770753601774 8.028717663685237 "
        "7.957910197648906 8.142233184927086 8.01441188355951 8.203000402082779 "
        "7.918791214448626 8.052364672808238 8.014499410512203 8.143716771872406 "
        "7.995847936620105 8.126642926641313 8.021558129031877 8.211719653169546 "
        "8.119372232012584 8.302609768165562 8.0997271598937 8.285614246488432"
    ),
    "3f_qs": (
        "0.011636067628482129 0.31113625663702377 0.677227675734494 0.03440009557782677 "
        "0.9441008684368026 0.0044551281870206134 0.017043907798350147 0.011527424497282735 "
        "0.7555815998689676 0.21119813188016148 0.02029613253163042 0.0013967112219580502"
    ),
    "3f_F": "8.226388732844018",
    "3f_G": (
        "6.088062980997878 6.091883530586605 6.0806012913527345 6.364615138428492 "
        "6.347314211487755 6.407947529091421 6.133136342252791 6.13806637826928 "
        "6.113174360496159 6.408127615247746 6.39536755873777 6.433476898864326"
    ),
    "intero_G": "6.834270431546015 4.559744223676245 6.051793625743904 7.3110503263692115",
}


def _pinned_outputs() -> dict[str, list[np.ndarray]]:
    """Engine outputs on fixed models, each computed every way the engine may take (first
    use of a likelihood or Policies and later ones; soft outcomes; novelty; level 4's call)."""
    out: dict[str, list[np.ndarray]] = {}

    def soft(seed: int, n: int) -> np.ndarray:
        x = np.random.default_rng(seed).gamma(0.5, size=n)
        return x / x.sum()

    m = random_model(np.random.default_rng(11), [5], [4, 3], [[0], [0]], [3], horizon=2)
    lik, pol = dm.DenseLikelihood(m.A, m.A_factor_list), dm.Policies(m.policies)
    posts = [dm.infer_states(lik, m.obs, m.D) for _ in range(2)]
    out["1f_qs"] = [p.qs[0] for p in posts]
    out["1f_F"] = [np.array([p.F]) for p in posts]
    soft_obs = [soft(21 + i, a.shape[0]) for i, a in enumerate(m.A)]
    out["1f_soft_qs"] = [dm.infer_states(lik, soft_obs, m.D).qs[0] for _ in range(2)]
    G, parts = dm.expected_free_energy(lik, m.B, m.C, posts[0].qs, pol, terms=True)
    out["1f_risk"] = [parts["risk"]]
    out["1f_G"] = [G] + [dm.expected_free_energy(lik, m.B, m.C, posts[0].qs, pol) for _ in range(2)]

    m = random_model(
        np.random.default_rng(12), [4, 5], [6, 3, 4], [[0, 1], [1], [0]], [3, 2], horizon=2
    )
    lik, pol = dm.DenseLikelihood(m.A, m.A_factor_list), dm.Policies(m.policies)
    posts = [dm.infer_states(lik, m.obs, m.D) for _ in range(2)]
    out["2f_qs"] = [np.concatenate(p.qs) for p in posts]
    out["2f_F"] = [np.array([p.F]) for p in posts]
    soft_obs = [soft(22 + i, a.shape[0]) for i, a in enumerate(m.A)]
    for rule in ("marginal", "expected"):
        runs = [dm.infer_states(lik, soft_obs, m.D, soft=rule) for _ in range(2)]
        out[f"2f_soft_{rule}_qs"] = [np.concatenate(p.qs) for p in runs]
    seq = dm.infer_states(lik, m.obs, m.D, 30, schedule="sequential")
    out["2f_sequential_qs"] = [np.concatenate(seq.qs)]
    out["2f_G"] = [dm.expected_free_energy(lik, m.B, m.C, posts[0].qs, pol) for _ in range(3)]
    rng = np.random.default_rng(32)
    pA = [rng.gamma(2.0, size=a.shape) + 0.1 for a in m.A]
    pB = [rng.gamma(2.0, size=b.shape) + 0.1 for b in m.B]
    A, B = [dm.dirichlet_mean(x) for x in pA], [dm.dirichlet_mean(x) for x in pB]
    out["2f_novelty_G"] = [
        dm.expected_free_energy(
            A, B, m.C, posts[0].qs, m.policies, A_factor_list=m.A_factor_list, a=pA, b=pB
        )
    ]

    m = random_model(
        np.random.default_rng(13),
        [3, 4, 5],
        [4, 6, 3, 5],
        [[0, 1, 2], [2, 0], [1], [1, 2]],
        [2, 2, 3],
    )
    lik, pol = dm.DenseLikelihood(m.A, m.A_factor_list), dm.Policies(m.policies)
    posts = [dm.infer_states(lik, m.obs, m.D) for _ in range(2)]
    out["3f_qs"] = [np.concatenate(p.qs) for p in posts]
    out["3f_F"] = [np.array([p.F]) for p in posts]
    out["3f_G"] = [dm.expected_free_energy(lik, m.B, m.C, posts[0].qs, pol) for _ in range(3)]

    # Level 4's call: one modality on three factors, A novelty, the A list new each call.
    rng = np.random.default_rng(14)
    a = rng.gamma(1.5, size=(3, 6, 4, 4)) + 0.05
    B = [
        rng.dirichlet(np.ones(6), size=(6, 1)).transpose(2, 0, 1),
        np.eye(4)[:, :, None],
        np.stack([np.eye(4)[:, [j] * 4] for j in range(4)], axis=2),
    ]
    C = dm.normalise_C([np.array([0.0, 2.0, -3.0])])
    qs = [rng.dirichlet(np.ones(n)) for n in (6, 4, 4)]
    pol = dm.Policies(np.array([[[0, 0, j]] * 3 for j in range(4)]))
    out["intero_G"] = [
        dm.expected_free_energy(
            [dm.dirichlet_mean(a)], B, C, qs, pol, A_factor_list=[[0, 1, 2]], a=[a]
        )
        for _ in range(2)
    ]
    return out


def test_outputs_are_pinned_on_fixed_models() -> None:
    """Posteriors, F and G on fixed models equal the pinned values to 1e-12 on every path
    (the generic first call, the tabulated later ones)."""
    got = _pinned_outputs()
    assert set(got) == set(PINNED)
    for key, runs in got.items():
        want = np.array(PINNED[key].split(), dtype=np.float64)
        for run in runs:
            assert run.shape == want.shape, key
            assert np.max(np.abs(run - want)) < 1e-12, key


def test_the_sizes_bench_has_one_row_per_model() -> None:
    """bench's discrete_sizes: one row per model from one factor of 3 states to the
    3-factor model, ours timed; pymdp's None without the peers extra (timings belong to the
    bench, not to a test)."""
    from aifpong.bench import discrete as bench

    rows = bench.bench_sizes(repeats=1, number=1, peers=False)
    assert len(rows) == len(bench.SMALL_SIZES) + 2
    assert rows[0]["states"] == [3] and rows[-1]["states"] == [20, 20, 20]
    for row, model in zip(rows, bench.size_models(), strict=True):
        assert set(row) == {"states", "factors", "policies", "horizon", "ours_us", "pymdp_us"}
        assert row["factors"] == len(row["states"]) == len(model.D)
        assert (row["policies"], row["horizon"]) == model.policies.shape[:2]
        assert isinstance(row["ours_us"], float) and row["ours_us"] > 0
        assert row["pymdp_us"] is None


@pytest.mark.parametrize(
    "num_states",
    [[3, 4], [3, 4, 2], [2, 3, 2, 2], [30, 40], [8, 9, 10], [5, 4, 6, 3]],
)
@pytest.mark.parametrize("extreme", [False, True])
def test_fused_sweeps_equal_the_generic_loop(num_states: list[int], extreme: bool) -> None:
    """The fused sweeps (one table for small models, one block per factor for larger ones)
    give the generic loop's posterior and F, for index and soft outcomes. ``extreme``: 40
    modalities whose ln-likelihoods span ~1400 nats, so the unnormalised sweeps overflow
    and the normalised ones take over."""
    rng = np.random.default_rng(sum(num_states))
    nm = 40 if extreme else 3
    A, deps = [], []
    for _ in range(nm):
        if extreme:
            a = np.full((2, *num_states), 1e-300)
            a[0][(slice(None), 0)] = 1.0
            a[1] = 1.0 - a[0]
        else:
            a = _rand_dist(rng, (3, *num_states))
        A.append(a)
        deps.append(list(range(len(num_states))))
    A.append(_rand_dist(rng, (3, num_states[0])))
    deps.append([0])
    obs = [0] * nm + [1]
    D = [_rand_dist(rng, (n,)) for n in num_states]
    lik = dm.DenseLikelihood(A, deps)
    ref = dm.infer_states(lik, obs, D, trace=True)  # trace: the generic loop
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(3):
            got = dm.infer_states(lik, obs, D)
        soft = [_rand_dist(rng, (a.shape[0],)) for a in A]
        pairs = [(ref, got)] + [
            (
                dm.infer_states(lik, soft, D, trace=True, soft=rule),
                dm.infer_states(lik, soft, D, soft=rule),
            )
            for rule in ("marginal", "expected")
        ]
    assert lik._fused not in (None, False)
    for a, b in pairs:
        for x, y in zip(a.qs, b.qs, strict=True):
            assert np.allclose(x, y, atol=1e-10)
        assert abs(a.F - b.F) < 1e-8


@pytest.mark.parametrize(
    "shape",
    [
        ([4], [3, 5], [[0], [0]], [3], 3),
        ([3], [3], [[0]], [6], 4),  # 1296 policies: steps scored one by one
        ([4, 5], [6, 3, 4], [[1, 0], [1], [0]], [3, 2], 2),
        ([3, 4, 2], [3, 2, 4], [[0, 2], [1], [0, 1, 2]], [2, 3, 2], 2),
        ([20, 20, 20], [6, 8, 8, 10], [[0, 1, 2], [0, 1], [1, 2], [2]], [5, 5, 5], 1),
    ],
)
def test_tabulated_G_equals_the_generic_path(shape: tuple) -> None:
    """Policies used again with one dense likelihood take the tables (:mod:`.tables`): the
    same G as the generic path, with C per step, policies using few of many actions (one
    product per action), float32 B; transitions as operators still take the generic path."""
    ns, no, deps, nu, horizon = shape
    m = random_model(np.random.default_rng(9), ns, no, deps, nu, horizon)
    qs = dm.infer_states(m.A, m.obs, m.D, A_factor_list=m.A_factor_list).qs
    lik = dm.DenseLikelihood(m.A, m.A_factor_list)
    rng = np.random.default_rng(10)
    C_steps = [dm.normalise_C([rng.normal(size=(horizon, n)) for n in no])]
    # Policies on the first and last of 40 actions of factor 0: all successors would be
    # mostly wasted, so that factor rolls out one action at a time.
    few = m.policies.copy()
    few[:, :, 0] = np.where(few[:, :, 0] % 2 == 0, 0, 39)
    B_many = [np.concatenate([m.B[0]] * 40, axis=2)[:, :, :40], *m.B[1:]]
    cases = [
        (m.policies, m.B, m.C),
        (m.policies, m.B, C_steps[0]),
        (m.policies, [b.astype(np.float32) for b in m.B], m.C),
        (few, B_many, m.C),
    ]
    for policies, B, C in cases:
        pol = dm.Policies(policies)
        # The generic path (terms) on its second call, which predicts as the tables do (one
        # joint table while small: a float32 B's columns sum to 1 only to ~1e-8, and the
        # joint table then differs from per-modality tables by that much).
        fresh = dm.DenseLikelihood(m.A, m.A_factor_list)
        for _ in range(2):
            ref, _ = dm.expected_free_energy(fresh, B, C, qs, pol, terms=True)
        for _ in range(2):  # the second use of the pair builds the tables
            G = dm.expected_free_energy(lik, B, C, qs, pol)
        assert pol.tables(lik) is not None
        assert np.max(np.abs(G - ref)) < 1e-12
    from scipy import sparse

    ops = [[sparse.csr_matrix(b[:, :, u]) for u in range(b.shape[2])] for b in m.B]
    pol = dm.Policies(m.policies)
    ref = dm.expected_free_energy(lik, m.B, m.C, qs, pol)
    G = dm.expected_free_energy(lik, ops, m.C, qs, pol)
    assert np.max(np.abs(G - ref)) < 1e-12
