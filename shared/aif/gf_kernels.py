"""Compiled kernels of the generalised filter's step and action, for a cached linearisation.

Once the filter has the curvature, its blocks and the phi-matrices of a step (a linear
model with fixed precisions has them from its second step on; see
:class:`shared.aif.continuous.GeneralizedFilter`), what remains of the step is a few
dozen products of arrays of a dozen entries: numpy spends far more on dispatching each
than on the arithmetic. These kernels do that arithmetic in one call, element by element,
the same sums as the numpy expressions they stand for (in another order: they agree to
round-off, as tests/test_aif_continuous.py checks against the filter without cache).

Symbols as in continuous.py: n, d embedding orders of states and causes; x (n, nx),
v (d, nv) the generalised means; u = [x~, v~] flattened order-major (nu = n nx + d nv);
f_x, f_v, g_x, g_v the Jacobians at order 0, f0 = f(x, v), g0 = g(x, v); nd = min(n, d).
Every array argument is float64 and C-contiguous (the wrappers in continuous.py see to it,
so that numba compiles one signature per kernel).
"""

from __future__ import annotations

import numba
import numpy as np

Array = np.ndarray

_jit = numba.njit(cache=True, nogil=True, fastmath=False)


@_jit
def generalised_motion(x: Array, v: Array, jx: Array, jv: Array, first: Array) -> Array:
    """h~ (n, m) of a map h linearised at order 0: h~_0 = first (h(x, v) itself),
    h~_i = h_x x^(i) + h_v v^(i) for 0 < i < nd, h~_i = h_x x^(i) beyond the causes'
    orders (h = g gives g~, h = f gives f~)."""
    n, nx = x.shape
    d, nv = v.shape
    m = first.shape[0]
    nd = min(n, d)
    out = np.empty((n, m))
    for r in range(m):
        out[0, r] = first[r]
    for i in range(1, n):
        for r in range(m):
            acc = 0.0
            for j in range(nx):
                acc += x[i, j] * jx[r, j]
            if i < nd:
                for j in range(nv):
                    acc += v[i, j] * jv[r, j]
            out[i, r] = acc
    return out


@_jit
def sensory_error(x: Array, v: Array, y: Array, gx: Array, gv: Array, g0: Array) -> Array:
    """eps_y = (y~ - g~).ravel(), g~ by :func:`generalised_motion` with g~_0 = g(x, v)."""
    return (y - generalised_motion(x, v, gx, gv, g0)).ravel()


@_jit
def _matvec(A: Array, b: Array) -> Array:
    out = np.zeros(A.shape[0])
    for r in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[r, k] * b[k]
        out[r] = acc
    return out


@_jit
def _dot(a: Array, b: Array) -> float:
    acc = 0.0
    for k in range(a.shape[0]):
        acc += a[k] * b[k]
    return acc


@_jit
def _quadratic(P: Array, e: Array) -> float:
    """e' P e."""
    return _dot(e, _matvec(P, e))


@_jit
def cached_step(
    x: Array,
    v: Array,
    eta: Array,
    y0: Array,
    fx: Array,
    fv: Array,
    gx: Array,
    gv: Array,
    f0: Array,
    g0: Array,
    EyPy: Array,
    ExPx: Array,
    Pi_y: Array,
    Pi_x: Array,
    Pi_v: Array,
    Du: Array,
    M: Array,
    closed: bool,
) -> tuple[Array, Array, float]:
    """One step of the filter from its start u at t - dt: (u + du, eps_y, F).

    eps_y as :func:`sensory_error` at y~(t - dt) = y0; f~_0 = f0, f~_i = f_x x^(i) +
    f_v v^(i); eps_x = D x~ - f~ (its top order (D~ x~)_(n-1) = f~_(n-1) when closed);
    eps_v = v~ - eta~. The flow dF/du = -(Ey' Pi_y eps_y + Ex' Pi_x eps_x) - [0, Pi_v eps_v];
    the forcing's first column D u + dF/du ((D~ u)_(n-1) = f~_(n-1) when closed), column k
    the sensations' k-th motion -Ey' Pi_y (D^k y~0) (orders shifted up by k); and
    du = sum_j M_j forcing[:, j] with M = [M_0, ..., M_(n-1)] the phi-matrices of the step's
    joint Jacobian. F = -1/2 (eps_y' Pi_y eps_y + eps_x' Pi_x eps_x + eps_v' Pi_v eps_v).
    """
    n, nx = x.shape
    d, nv = v.shape
    ny = y0.shape[1]
    nu = n * nx + d * nv
    eps_y = sensory_error(x, v, y0, gx, gv, g0)
    ft = generalised_motion(x, v, fx, fv, f0)  # f~ (n, nx)
    eps_x = np.empty(n * nx)
    for i in range(n):
        for r in range(nx):
            if i < n - 1:
                shifted = x[i + 1, r]
            elif closed:
                shifted = ft[i, r]
            else:
                shifted = 0.0
            eps_x[i * nx + r] = shifted - ft[i, r]
    eps_v = (v - eta).ravel()
    Pv_ev = _matvec(Pi_v, eps_v)
    dF = -(_matvec(EyPy, eps_y) + _matvec(ExPx, eps_x))
    for k in range(d * nv):
        dF[n * nx + k] -= Pv_ev[k]
    u = np.concatenate((x.ravel(), v.ravel()))
    forcing0 = _matvec(Du, u) + dF
    if closed:
        for r in range(nx):
            forcing0[(n - 1) * nx + r] = ft[n - 1, r] + dF[(n - 1) * nx + r]
    du = _matvec(M[:, :nu], forcing0)
    motion = np.zeros(n * ny)
    for k in range(1, n):
        # D^k y~0: the sensations' orders shifted up by k (zero beyond the top).
        for i in range(n * ny):
            motion[i] = 0.0
        for i in range(n - k):
            for c in range(ny):
                motion[i * ny + c] = y0[i + k, c]
        forcing_k = -_matvec(EyPy, motion)
        du += _matvec(M[:, k * nu : (k + 1) * nu], forcing_k)
    F = -0.5 * (_quadratic(Pi_y, eps_y) + _quadratic(Pi_x, eps_x) + _dot(eps_v, Pv_ev))
    return u + du, eps_y, F


@_jit
def action_flow(
    x: Array,
    v: Array,
    y: Array,
    gx: Array,
    gv: Array,
    g0: Array,
    G: Array,
    Pi_y: Array,
    Pi_a: Array,
    a: Array,
) -> tuple[Array, Array]:
    """(da/dt, its Jacobian) of action at the posterior: with eps_y from
    :func:`sensory_error` at the newest y~ and G = dy~/da,
    da/dt = -G' Pi_y eps_y - Pi_a a and J = -(G' Pi_y G) - Pi_a."""
    eps_y = sensory_error(x, v, y, gx, gv, g0)
    na = G.shape[1]
    GP = np.zeros((na, G.shape[0]))
    for p in range(na):
        for c in range(G.shape[0]):
            acc = 0.0
            for r in range(G.shape[0]):
                acc += G[r, p] * Pi_y[r, c]
            GP[p, c] = acc
    flow = -_matvec(GP, eps_y) - _matvec(Pi_a, a)
    J = np.empty((na, na))
    for p in range(na):
        for q in range(na):
            acc = 0.0
            for c in range(G.shape[0]):
                acc += GP[p, c] * G[c, q]
            J[p, q] = -acc - Pi_a[p, q]
    return flow, J


def warm() -> None:
    """Compile (or load from numba's cache) every kernel for the one signature the filter
    calls: float64 C arrays, writable (a read-only array is another numba type)."""
    n, nx, nv, ny = 2, 2, 1, 1
    nu = n * nx + n * nv
    x, v = np.zeros((n, nx)), np.zeros((n, nv))
    y = np.zeros((n, ny))
    fx, fv, gx, gv = np.zeros((nx, nx)), np.zeros((nx, nv)), np.zeros((ny, nx)), np.zeros((ny, nv))
    EyPy, ExPx = np.zeros((nu, n * ny)), np.zeros((nu, n * nx))
    Pi_y, Pi_x, Pi_v = np.eye(n * ny), np.eye(n * nx), np.eye(n * nv)
    cached_step(
        x, v, v.copy(), y, fx, fv, gx, gv, np.zeros(nx), np.zeros(ny), EyPy, ExPx, Pi_y,
        Pi_x, Pi_v, np.zeros((nu, nu)), np.zeros((nu, n * nu)), False,
    )  # fmt: skip
    action_flow(x, v, y, gx, gv, np.zeros(ny), np.zeros((n * ny, 1)), Pi_y, np.eye(1), np.zeros(1))


if __name__ == "__main__":
    warm()  # the image compiles the kernels at build time (docker/Dockerfile)
