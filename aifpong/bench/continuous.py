"""Continuous-engine and link benchmark (microseconds per call, median of repeats).

- ``gf_step_us``: one :meth:`GeneralizedFilter.step` of a level-3-sized model: 8 hidden
  states (ball x, y, vx, vy; two paddles' y, vy), 2 causes (the paddles' targets), 4
  sensations (ball x, y, both paddles' y), embedding orders n = 3 (states, sensations)
  and d = 2 (causes), analytic Jacobians. Target < 300 us.
- ``gf_step_numeric_us``: the same step with finite-difference Jacobians.
- ``gf_action_us``: one :meth:`GeneralizedFilter.action` (one action, on the paddle).
- ``proprio_filter_step_us``: one level-3 :meth:`GameBelief.step` (services/proprio: its
  model, the filter step, the walls, action and the order-0 covariance block it reports)
  on a ball moving across the table, every sample seen.
- ``bmr_us``: :func:`bmr_log_evidence` over 512 candidate means in 2-D (a shared reduced
  covariance); ``bmr_shifted_us`` DESIGN's shifted-mean special case, same candidates.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from shared.aif.continuous import GeneralizedFilter
from shared.aif.link import bmr_log_evidence, bmr_shifted_means


def _median_us(fn: Callable[[], object], repeats: int, inner: int) -> float:
    """Median over repeats of the mean time of inner calls, in microseconds."""
    for _ in range(inner):  # warm caches and allocations
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - start) / inner)
    return float(np.median(times)) * 1e6


def level3_like_filter(numeric: bool = False) -> GeneralizedFilter:
    """Ballistic ball, two damped paddles attracted to their causes (targets)."""
    k, c = 4.0, 3.0  # paddle spring and damping
    A = np.zeros((8, 8))
    A[0, 2] = A[1, 3] = 1.0  # ball position <- velocity
    A[4, 5] = A[6, 7] = 1.0
    A[5, 4] = A[7, 6] = -k
    A[5, 5] = A[7, 7] = -c
    B = np.zeros((8, 2))
    B[5, 0] = B[7, 1] = k
    C = np.zeros((4, 8))
    C[0, 0] = C[1, 1] = C[2, 4] = C[3, 6] = 1.0
    jac = {}
    if not numeric:
        jac = dict(
            df_dx=lambda x, v: A,
            df_dv=lambda x, v: B,
            dg_dx=lambda x, v: C,
            dg_dv=lambda x, v: np.zeros((4, 2)),
        )
    dy_da = np.zeros((12, 1))
    dy_da[4 + 2, 0] = 1.0  # action moves the own paddle: its y' (order 1)
    return GeneralizedFilter(
        lambda x, v: A @ x + B @ v,
        lambda x, v: C @ x,
        8,
        2,
        4,
        Pz=np.exp(4),
        Pw=np.exp(2),
        Pv=1.0,
        n=3,
        d=2,
        s=0.5,
        dt=1 / 60,
        dy_da=dy_da,
        **jac,
    )


def _proprio_step() -> Callable[[], object]:
    """One GameBelief step per call, the embedded ball sweeping back and forth in x."""
    from services.proprio.filter import GameBelief  # level 3's service code: imported late

    belief, i = GameBelief(0.8), [0]
    P = np.diag([1e-4, 1e-4, 1e-2, 1e-2])

    def step() -> None:
        i[0] += 1
        bx = 0.5 * np.sin(i[0] * 0.01)
        belief.step(0.0, np.array([bx, 0.1, 0.005 * np.cos(i[0] * 0.01), 0.0]), P, 0.0)

    return step


def bench_continuous(quick: bool) -> dict[str, float]:
    """The figures above; quick uses fewer repeats."""
    repeats, inner = (5, 100) if quick else (20, 300)
    rng = np.random.default_rng(0)
    ys = rng.standard_normal((64, 4)) * 0.1
    out: dict[str, float] = {}
    for key, numeric in (("gf_step_us", False), ("gf_step_numeric_us", True)):
        filt, i = level3_like_filter(numeric), [0]

        def step(filt=filt, i=i) -> None:
            i[0] = (i[0] + 1) % len(ys)
            filt.step(ys[i[0]])

        out[key] = _median_us(step, repeats, inner)
    filt = level3_like_filter()
    filt.step(ys[0])
    out["gf_action_us"] = _median_us(filt.action, repeats, inner)
    out["proprio_filter_step_us"] = _median_us(_proprio_step(), repeats, inner)
    qE, qC = np.array([0.1, -0.2]), np.eye(2) * 0.02
    pE, pC = np.zeros(2), np.eye(2) * 0.5
    cands = rng.uniform(-1, 1, (512, 2))
    rC = np.eye(2) * 0.05
    out["bmr_us"] = _median_us(lambda: bmr_log_evidence(qE, qC, pE, pC, cands, rC), repeats, inner)
    out["bmr_shifted_us"] = _median_us(
        lambda: bmr_shifted_means(qE, qC, pE, pC, cands), repeats, inner
    )
    return out


if __name__ == "__main__":
    print(bench_continuous(quick=False))
