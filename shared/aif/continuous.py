"""Generalised filtering (the DEM D-step) with action, in generalised coordinates of motion.

Model (continuous time, states x in R^nx, causes v in R^nv, sensations y in R^ny)::

    x' = f(x, v) + w        w ~ N(0, Pi_w^-1), smoothness s
    y  = g(x, v) + z        z ~ N(0, Pi_z^-1), smoothness s
    v  = eta + u_v          u_v ~ N(0, Pi_v^-1)

Generalised coordinates stack a variable and its temporal derivatives:
x~ = [x, x', ..., x^(n-1)], y~ likewise to order n, v~ = [v, ..., v^(d-1)].
D is the block shift (D x~)_i = x~_(i+1) with a zero last order. The noise is analytic
with the Gaussian autocorrelation rho(h) = exp(-h^2 / (4 s^2)), so the covariance of
generalised noise is S_ij = (-1)^i rho^(i+j)(0) and its precision R = S^-1
(:func:`temporal_precision`); generalised precisions are kron(R, Pi).

Prediction errors (higher orders of f and g linearised at order 0, as SPM does)::

    eps_y = y~ - g~(x~, v~),   g~_i = g(x, v) for i = 0, g_x x^(i) + g_v v^(i) for i > 0
    eps_x = D x~ - f~(x~, v~), f~_i likewise
    eps_v = v~ - eta~

The top order: x~ stops at x^(n-1), so (D x~)_(n-1) = x^(n) is not represented. SPM's D sets
it to 0: eps_x^(n-1) = -f~_(n-1), a prior pulling the model's n-th derivative to 0, and a
flow that leaves x^(n-1) standing still. With ``closed_motion`` the states' motion is closed
with the model instead,

    (D~ x~)_(n-1) = f~_(n-1) = f_x x^(n-1) + f_v v^(n-1)      (f(x, v) itself when n = 1)

(the model's own prediction of the order it does not carry), used for D in eps_x and in the
flow alike. Then eps_x^(n-1) = 0 identically, which conditions the generalised state noise
on w^(n-1) = 0: the remaining orders keep the top-left block of kron(R, Pi_w) as their
precision (at n = 1 the states keep no prior at all). And the path of consistent motion
{x^(i+1) = f~_i} is invariant under the flow: on it the prior part of dF/du vanishes and
D~ u moves along it, so without data the mean follows the model's flow exactly at any
precision. SPM's D does not: a lightly damped oscillator sampled at 100 Hz (s = dt / 2)
leaves its own path within a period, x^(n-1) standing still while the weak precisions of
the higher orders (R_ii ~ s^(2i)) barely pull it back. On white samples (1 Hz, damping
ratio 0.1) its state RMSE is 1.13 x the Kalman filter's at the best precisions an optimiser
found, the closed filter's 1.03 x.

Free energy under the Laplace assumption (up to constants) and the filter's flow::

    F = -1/2 (eps_y' Pi_y eps_y + eps_x' Pi_x eps_x + eps_v' Pi_v eps_v)
    du/dt = D u + dF/du,     u = [x~, v~]     (D~ for the states with closed_motion)

integrated over each sample interval dt jointly with the sensations (dy~/dt = D y~) by
local linearisation (:func:`local_linear_step`): du = (expm(dt J) - I) J^-1 f, J the
Jacobian of the joint flow. The conditional covariance is Sigma = (-d2F/du2)^-1. A linear
model with fixed precisions has the same J every step: the increment is then a product
with phi-matrices computed once (:func:`phi_matrices`, :class:`PhiCache`), and H, J and
Sigma are kept too.

Generalised sensations from samples: the filter keeps the last n samples and fits the
polynomial of degree n-1 through them (causal Taylor embedding, the online version of
SPM's spm_DEM_embed). Its derivatives at the newest sample are y~(t); the joint flow is
integrated from t - dt (the polynomial's y~ there, and the previous posterior) to t, so
the returned mean is the estimate at the time of the newest sample. Before n samples have
arrived the polynomial uses those there are (higher orders zero). For white sampled noise
choose s <= dt / 2: the derivative orders then carry little precision. The converse
matters: s of many dt on white samples makes the model trust derivative orders that the
differences fill with amplified noise (y'' ~ noise / dt^2). With rough noise (small s) the
motion x' is weakly constrained and the equilibrium of the flow (D u = -dF/du) may keep a
believed motion, biasing slowly identified causes toward their prior.

Action (ADEM): sensations depend on action a through a declared sensory effect
dy~/da (which generalised sensations action changes, and how); the agent descends free
energy, da/dt = dF/da = -(d eps_y / da)' Pi_y eps_y - Pi_a a, with d eps_y / da = dy~/da
and a small prior precision Pi_a pulling a to 0; also integrated by local linearisation.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from math import factorial

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv

from shared.aif import gf_kernels

Array = np.ndarray
Flow = Callable[[Array, Array], Array]
Jac = Callable[[Array, Array], Array] | None


def temporal_precision(n: int, s: float) -> tuple[Array, Array]:
    """(S, R): covariance S and precision R = S^-1 of n orders of generalised noise.

    S_ij = (-1)^i rho^(i+j)(0) for rho(h) = exp(-h^2 / (4 s^2)). Odd derivatives of rho
    vanish at 0 and the even ones follow from its Taylor series,
    rho^(2k)(0) = (-1)^k (2k)! / (k! (4 s^2)^k).
    """
    rho = np.zeros(2 * n - 1)
    for k in range(n):
        rho[2 * k] = (-1) ** k * factorial(2 * k) / (factorial(k) * (4.0 * s * s) ** k)
    S = np.empty((n, n))
    for i in range(n):
        S[i] = (-1) ** i * rho[i : i + n]
    return S, np.linalg.inv(S)


def shift_operator(n: int, m: int) -> Array:
    """D for n orders of an m-vector: (D u)_i = u_(i+1), the last order 0."""
    return np.kron(np.eye(n, k=1), np.eye(m))


_TAYLOR = 1.0 / np.array([factorial(k) for k in range(19)])  # 1 / k!, k = 0..18
# Row j: the coefficients of A, A^2, A^3 in the Paterson-Stockmeyer block B_j (0 past 18).
_TAYLOR_BLOCKS = np.array(
    [[_TAYLOR[4 * j + i] if 4 * j + i < 19 else 0.0 for i in (1, 2, 3)] for j in range(5)]
)


def expm_small(A: Array) -> Array:
    """Matrix exponential: scaling and squaring with a degree-18 Taylor polynomial.

    A is scaled by 2^-j to 1-norm <= 1, where the truncation error is below
    1 / 19! < 1e-17 relative; the polynomial is evaluated Paterson-Stockmeyer style in
    powers of A^4 (7 products, no linear solve), then squared j times. numpy-only on
    purpose: matrix products are cheap at these sizes while a LAPACK solve is not, and
    scipy's own LAPACK can spin threads (milliseconds on a loaded machine).
    """
    norm = float(np.abs(A).sum(axis=0).max())
    squarings = max(0, int(np.ceil(np.log2(norm)))) if norm > 1.0 else 0
    m = A.shape[0]
    # Powers [A, A^2, A^3] written into one buffer: the blocks below are then one product.
    P = np.empty((3, m, m))
    np.multiply(A, 1.0 / 2.0**squarings, out=P[0])
    np.matmul(P[0], P[0], out=P[1])
    np.matmul(P[1], P[0], out=P[2])
    A4 = P[1] @ P[1]
    # All blocks B_j = sum_(i < 4) c_(4j+i) A^i at once: one contraction over [A, A2, A3].
    B = (_TAYLOR_BLOCKS @ P.reshape(3, m * m)).reshape(5, m, m)
    B.reshape(5, m * m)[:, :: m + 1] += _TAYLOR[::4, None]
    # p(A) = B_0 + A^4 (B_1 + A^4 (B_2 + A^4 (B_3 + A^4 B_4))).
    E = B[4]
    for j in (3, 2, 1, 0):
        E = A4 @ E
        E += B[j]
    for _ in range(squarings):
        E = E @ E
    return E


def forced_increment(J: Array, forcing: Array, dt: float) -> Array:
    """u(dt) - u(0) for du/dt = J (u - u(0)) + sum_k forcing[:, k] t^k / k!, exactly.

    The top-right column of expm(dt [[J, F], [0, N]]), N the shift that makes the clock
    e_k = t^k / k! (e_k' = e_(k-1), e_0 = 1). With one column this is local linearisation,
    (expm(dt J) - I) J^-1 f, finite for singular J too. The forcing columns are scaled by
    a similarity transform (divided by c, the result multiplied by c) so that large
    forcing does not inflate the norm and the number of squarings.
    """
    m, k = forcing.shape
    A = np.zeros((m + k, m + k))
    np.multiply(J, dt, out=A[:m, :m])
    # The clock's subdiagonal (e_k' = e_(k-1)), a strided view of the flat matrix.
    A.reshape(-1)[(m + 1) * (m + k) + m :: m + k + 1] = dt
    F = forcing * dt
    c = max(1.0, float(np.abs(F).sum(axis=0).max()) / max(1.0, float(np.abs(A).sum(axis=0).max())))
    np.divide(F, c, out=A[:m, m:])
    return expm_small(A)[:m, m] * c


def phi_matrices(J: Array, dt: float, k: int) -> Array:
    """M = [M_0, ..., M_(k-1)] (m, k m), M_j = dt^(j+1) phi_(j+1)(dt J), so that

        forced_increment(J, forcing, dt) = sum_j M_j forcing[:, j] = M @ forcing.ravel("F"),

    phi_p(z) = sum_i z^i / (i + p)! (phi_1(z) = (e^z - 1) / z). Column i of every M_j from
    one exponential of forced_increment's (m + k)-square matrix, forcing e_i on the top
    clock order only: started from the clock's order c instead of 0 the forcing arrives as
    t^(k-1-c) / (k-1-c)!, so the c-th column of its top-right block is M_(k-1-c) e_i. m
    small exponentials rather than one of the (k + 1) m-square block matrix
    [[J, I, 0, ...], [0, 0, I, ...], ...], whose products are large enough for OpenBLAS to
    thread them (a hundredfold slower when the other cores are busy).
    """
    m = J.shape[0]
    size = m + k
    A = np.zeros((size, size))
    np.multiply(J, dt, out=A[:m, :m])
    A.reshape(-1)[(m + 1) * size + m :: size + 1] = dt  # the clock, as in forced_increment
    M = np.empty((m, k, m))
    for i in range(m):
        A[:m, m + k - 1] = 0.0
        A[i, m + k - 1] = dt
        # Clock columns c = 0..k-1 hold M_(k-1-c) e_i: reversed, M_0 e_i .. M_(k-1) e_i.
        M[:, :, i] = expm_small(A)[:m, m:][:, ::-1]
    return M.reshape(m, k * m)


class PhiCache:
    """A small LRU of :func:`phi_matrices` keyed on the exact bytes of (J, dt, k).

    A linear model with fixed precisions has the same Jacobian J every step, so its
    increments need one exponential in all; comparing J's bytes costs microseconds, the
    exponential it saves a fraction of a millisecond. ``hits`` counts lookups answered
    from the cache, ``misses`` the others, ``computed`` the phi_matrices evaluated.
    """

    def __init__(self, size: int = 4) -> None:
        self.size = size
        # None: (J, dt, k) seen once, its M not computed (see increment).
        self._store: OrderedDict[tuple, Array | None] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self.computed = 0

    def _lookup(self, J: Array, dt: float, k: int, compute: bool) -> Array | None:
        """M for (J, dt, k) if stored; else computed if ``compute`` (or if seen before)."""
        key = (J.shape, J.tobytes(), float(dt), k)
        M = self._store.get(key)
        if M is not None:
            self.hits += 1
        else:
            self.misses += 1
            if compute or key in self._store:
                M = phi_matrices(J, dt, k)
                self.computed += 1
            self._store[key] = M
        self._store.move_to_end(key)
        if len(self._store) > self.size:
            self._store.popitem(last=False)
        return M

    def matrices(self, J: Array, dt: float, k: int) -> Array | None:
        """phi_matrices(J, dt, k) if (J, dt, k) was seen before (computed now at its second
        sight), else None: the caller integrates with forced_increment, as increment does."""
        return self._lookup(J, dt, k, compute=False)

    def get(self, J: Array, dt: float, k: int) -> Array:
        """phi_matrices(J, dt, k), computed only if (J, dt, k) is not among the last few."""
        M = self._lookup(J, dt, k, compute=True)
        assert M is not None
        return M

    def increment(self, J: Array, forcing: Array, dt: float) -> Array:
        """forced_increment(J, forcing, dt) = sum_j M_j forcing[:, j], M from the cache.

        M takes m exponentials, forced_increment one: so M is computed when (J, dt, k)
        comes a second time, and a J that changes every step costs only forced_increment
        and the comparison.
        """
        M = self.matrices(J, dt, forcing.shape[1])
        if M is None:
            return forced_increment(J, forcing, dt)
        return M @ forcing.ravel(order="F")


def local_linear_step(f: Array, J: Array, dt: float) -> Array:
    """du = (expm(dt J) - I) J^-1 f, the exact increment of du/dt = f + J (u - u0) over dt.

    Computed as the top-right column of expm(dt [[J, f], [0, 0]]), which equals
    (expm(dt J) - I) J^-1 f where J is invertible and stays finite where it is singular
    (it is the series dt sum_k (dt J)^k f / (k+1)!). A 1 x 1 system has the closed form
    du = dt phi_1(dt J) f, phi_1(z) = (e^z - 1) / z (1 at z = 0): no exponential of a matrix.
    """
    if J.size == 1:
        z = dt * float(J.flat[0])
        phi1 = math.expm1(z) / z if z != 0.0 else 1.0
        return f * (dt * phi1)
    return forced_increment(J, f[:, None], dt)


def numerical_jacobian(fun: Flow, x: Array, v: Array, wrt: int, h: float = 1e-6) -> Array:
    """Central finite differences of fun(x, v) with respect to x (wrt=0) or v (wrt=1)."""
    base = (x, v)[wrt]
    out0 = np.asarray(fun(x, v), dtype=float)
    J = np.empty((out0.size, base.size))
    for k in range(base.size):
        step = h * max(1.0, abs(base[k]))
        hi, lo = base.copy(), base.copy()
        hi[k] += step
        lo[k] -= step
        args_hi = (hi, v) if wrt == 0 else (x, hi)
        args_lo = (lo, v) if wrt == 0 else (x, lo)
        J[:, k] = (np.asarray(fun(*args_hi)) - np.asarray(fun(*args_lo))) / (2 * step)
    return J


def _as_precision(P: float | Array, m: int) -> Array:
    """A scalar, a diagonal vector or a full matrix as an m x m precision matrix."""
    P = np.asarray(P, dtype=float)
    if P.ndim == 0:
        return float(P) * np.eye(m)
    if P.ndim == 1:
        return np.diag(P)
    return P


class _Linearisation:
    """What one step needs that depends only on the Jacobians and the precisions:
    EyPy = Ey' Pi_y, ExPx = Ex' Pi_x, the curvature H = d2F/du2, the joint Jacobian
    J = D + H (D~ with closed_motion) and, once asked for, Sigma = (-H)^-1. Read-only by
    contract: the filter shares them between the steps that hit the same entry."""

    __slots__ = ("ExPx", "EyPy", "H", "J", "cov")

    def __init__(self, EyPy: Array, ExPx: Array, H: Array, J: Array) -> None:
        self.EyPy, self.ExPx, self.H, self.J = EyPy, ExPx, H, J
        self.cov: Array | None = None


class GeneralizedFilter:
    """Online generalised filter: one sample in, the posterior mean of x out.

    Attributes after each :meth:`step`: ``x`` (n, nx) and ``v`` (d, nv) generalised
    means, ``y`` (n, ny) the generalised sensations y~, ``eps_y`` the sensory prediction
    error, ``cov`` the conditional covariance Sigma of [x~, v~] (order-major, as ``mu``),
    ``F`` the free energy at the start of the last interval (Laplace, without its
    log-determinant terms).
    """

    def __init__(
        self,
        f: Flow,
        g: Flow,
        nx: int,
        nv: int,
        ny: int,
        Pz: float | Array,
        Pw: float | Array,
        Pv: float | Array = 1.0,
        eta: Array | None = None,
        n: int = 3,
        d: int = 2,
        s: float = 0.5,
        dt: float = 1.0,
        x0: Array | None = None,
        df_dx: Jac = None,
        df_dv: Jac = None,
        dg_dx: Jac = None,
        dg_dv: Jac = None,
        dy_da: Array | None = None,
        Pa: float | Array = 1e-2,
        action_dt: float | None = None,
        closed_motion: bool = False,
        cache: bool = True,
    ) -> None:
        """Set up the model; see the module docstring for the symbols.

        dy_da: the sensory effect of action, shape (n * ny, na) on generalised sensations
        (order-major, like y~.ravel()) or (ny, na) meaning order 0 only; None: no action.
        Pa: prior precision of action (scalar, diagonal or matrix).
        action_dt: the interval over which :meth:`action` integrates da/dt each step (None:
        dt). A longer one is a faster reflex: with a plant that answers within a step (a
        velocity servo), action can settle where its predicted effect nulls eps_y instead of
        creeping toward it at the rate dy~/da' Pi_y dy~/da.
        closed_motion: close the states' top order with the model, (D~ x~)_(n-1) = f~_(n-1)
        instead of 0 (module docstring). False (default): SPM's truncated D.
        cache: reuse what depends only on the Jacobians and precisions while they stay the
        same (byte for byte): the curvature H, the joint Jacobian J, its phi-matrices
        (:class:`PhiCache`) and Sigma. False recomputes all of it every step (the reference
        the cached path is tested against; they agree to round-off).
        """
        self.f, self.g = f, g
        self.nx, self.nv, self.ny, self.n, self.d = nx, nv, ny, n, d
        self.s, self.dt = s, dt
        self.closed_motion = closed_motion
        self._jac = (df_dx, df_dv, dg_dx, dg_dv)
        self.S, self.R = temporal_precision(n, s)
        _, Rd = temporal_precision(d, s)
        # Generalised precisions: kron(R, Pi), block (i, j) = R_ij Pi for orders i, j.
        self._R_eye = np.kron(self.R, np.eye(ny))  # kron(R, I), for a diagonal Pi_z
        self._masks: dict[bytes, Array] = {}
        self._tile = np.tile(np.arange(ny), n)  # channel of each generalised row: p[_tile]
        self.set_sensory_precision(Pz)
        self.Pi_x = np.kron(self.R, _as_precision(Pw, nx))
        self.Pi_v = np.kron(Rd, _as_precision(Pv, nv))
        self.eta = np.zeros((d, nv))
        if eta is not None:
            self.set_eta(eta)
        self.x = np.zeros((n, nx))
        if x0 is not None:
            self.x[0] = x0
        self.v = self.eta.copy()
        self.y = np.zeros((n, ny))
        self._setup_operators()
        self._setup_embedding()
        self._setup_action(dy_da, Pa)
        self.action_dt = dt if action_dt is None else action_dt
        self._H = -np.eye(self.nu)
        self._eye_u = np.eye(self.nu)
        self._cov: Array | None = None
        self.cache = cache
        # A few entries each: a sense that switches between precisions (the eye's sensed
        # and blind Pi_z) keeps one per value, for the step's J and the action's alike; a
        # linear model with fixed precisions misses once and then hits every step.
        self.phi_cache = PhiCache(size=8)
        self._lin: OrderedDict[bytes, _Linearisation] = OrderedDict()
        self._lin_now: _Linearisation | None = None
        self.eps_y = np.zeros(n * ny)
        self.F = 0.0

    # -- constant pieces, computed once -----------------------------------------------
    def _setup_operators(self) -> None:
        n, d, nx, nv, ny = self.n, self.d, self.nx, self.nv, self.ny
        self.nu = n * nx + d * nv
        self.Dy = shift_operator(n, ny)
        Du = np.zeros((self.nu, self.nu))
        Du[: n * nx, : n * nx] = shift_operator(n, nx)
        Du[n * nx :, n * nx :] = shift_operator(d, nv)
        self.Du = Du
        # d eps_x / d x~ = D - I (x) f_x; its constant part D is set here.
        self._Dx = shift_operator(n, nx)
        # Causes enter orders 0..min(n, d)-1 of the state and sensory equations.
        self._nd = min(n, d)
        self._forcing = np.zeros((self.nu, n))
        self._jac_key: bytes | None = None
        self._jac_blocks: tuple[Array, Array] = (np.zeros(0), np.zeros(0))

    def _setup_embedding(self) -> None:
        """Taylor embedding: y~(t) = E [y_t, y_(t-dt), ...], and y~(t - dt) = B y~(t)."""
        n, dt = self.n, self.dt
        self._E = []
        for k in range(1, n + 1):
            T = np.array([[(-j * dt) ** i / factorial(i) for i in range(k)] for j in range(k)])
            self._E.append(np.linalg.inv(T))
        # Polynomial motion backwards by dt: y~(t - dt) = expm(-dt D) y~(t), exactly.
        self._back = expm_small(-dt * np.eye(n, k=1))
        self._hist: list[Array] = []

    def _setup_action(self, dy_da: Array | None, Pa: float | Array) -> None:
        self.dy_da = None
        self.a = np.zeros(0)
        if dy_da is None:
            return
        dy_da = np.asarray(dy_da, dtype=float)
        if dy_da.shape[0] == self.ny:
            full = np.zeros((self.n * self.ny, dy_da.shape[1]))
            full[: self.ny] = dy_da
            dy_da = full
        self.dy_da = np.ascontiguousarray(dy_da)
        self.a = np.zeros(dy_da.shape[1])
        self.Pi_a = np.ascontiguousarray(_as_precision(Pa, dy_da.shape[1]))

    def set_sensory_precision(self, Pz: float | Array, orders: Array | None = None) -> None:
        """Pi_y = M kron(R, Pi_z) M: change the sensory precision between steps (e.g. a
        sense that is missing this step, or evidence that comes with its own precision).

        orders (ny,) ints: how many orders of motion of each channel are sensed; M masks
        the rest out (a snapshot of a position senses order 0 only: its finite-difference
        velocity would be noise). None: every order of every channel.
        """
        Pz = np.asarray(Pz, dtype=float)
        if Pz.ndim == 2:
            Pi_y = np.kron(self.R, Pz)
        else:
            # Diagonal Pi_z: kron(R, diag(p)) = kron(R, I) scaled column-wise by p tiled over
            # the orders, the same products without rebuilding the Kronecker product each step.
            Pi_y = self._R_eye * (Pz[self._tile] if Pz.ndim == 1 else Pz)
        if orders is not None:
            Pi_y = Pi_y * self._order_mask(orders)
        self.Pi_y = Pi_y

    def _order_mask(self, orders: Array) -> Array:
        """M M' with M[i ny + c] = 1 if order i < orders[c] (order-major), cached."""
        orders = np.broadcast_to(np.asarray(orders, dtype=np.int64), (self.ny,))
        key = orders.tobytes()
        mask = self._masks.get(key)
        if mask is None:
            sensed = (np.arange(self.n)[:, None] < orders[None, :]).reshape(-1)
            mask = np.outer(sensed, sensed).astype(float)
            self._masks[key] = mask
        return mask

    def set_eta(self, eta: Array) -> None:
        """Prior mean of the causes: eta (nv,) at order 0, or generalised (d, nv)."""
        eta = np.asarray(eta, dtype=float)
        self.eta[:] = 0.0
        if eta.ndim == 1:
            self.eta[0] = eta
        else:
            self.eta[: eta.shape[0]] = eta

    @property
    def cov(self) -> Array:
        """Conditional covariance Sigma = (-d2F/du2)^-1 of [x~, v~] at the last step."""
        if self._cov is None:
            lin = self._lin_now
            if lin is not None and lin.cov is not None:
                self._cov = lin.cov  # the same H as a step before: the same Sigma
                return self._cov
            # Computed on demand: the step itself never needs it. LAPACK's gesv against the
            # identity is what numpy.linalg.inv does, without its Python-level checks (a
            # third of its time at this size); the same result to the last bit here.
            *_, cov, info = _dgesv(-self._H, self._eye_u, overwrite_a=1, overwrite_b=0)
            if info != 0:
                raise np.linalg.LinAlgError("Singular matrix")
            if lin is not None:
                cov.flags.writeable = False  # shared with later steps of the same H
                lin.cov = cov
            self._cov = cov
        return self._cov

    def cause_moments(self) -> tuple[Array, Array, Array, Array]:
        """(qE, qC, pE, pC) of the causes at order 0: posterior and prior, for the link.

        qC is the order-0 cause block of Sigma; pC the order-0 block of the generalised
        prior covariance (kron(R_d, Pi_v))^-1 (the marginal prior, which differs from
        Pi_v^-1 once d >= 3 because the orders are correlated).
        """
        i, nv = self.n * self.nx, self.nv
        pC = np.linalg.inv(self.Pi_v)[:nv, :nv]
        return self.v[0].copy(), self.cov[i : i + nv, i : i + nv].copy(), self.eta[0].copy(), pC

    @property
    def mu(self) -> Array:
        """Generalised means [x~, v~] flattened order-major."""
        return np.concatenate([self.x.ravel(), self.v.ravel()])

    # -- the step ----------------------------------------------------------------------
    def embed(self, y: Array) -> Array:
        """Push sample y; return y~(t) (n, ny) from the polynomial through recent samples."""
        self._hist.insert(0, np.asarray(y, dtype=float).reshape(self.ny))
        del self._hist[self.n :]
        k = len(self._hist)
        out = np.zeros((self.n, self.ny))
        out[:k] = self._E[k - 1] @ np.array(self._hist)
        return out

    def _jacobians(self, x: Array, v: Array) -> tuple[Array, Array, Array, Array]:
        df_dx, df_dv, dg_dx, dg_dv = self._jac
        fx = df_dx(x, v) if df_dx else numerical_jacobian(self.f, x, v, 0)
        fv = df_dv(x, v) if df_dv else numerical_jacobian(self.f, x, v, 1)
        gx = dg_dx(x, v) if dg_dx else numerical_jacobian(self.g, x, v, 0)
        gv = dg_dv(x, v) if dg_dv else numerical_jacobian(self.g, x, v, 1)
        # As float arrays: their bytes key the cache of the error Jacobians.
        return (
            np.asarray(fx, dtype=float).reshape(self.nx, self.nx),
            np.asarray(fv, dtype=float).reshape(self.nx, self.nv),
            np.asarray(gx, dtype=float).reshape(self.ny, self.nx),
            np.asarray(gv, dtype=float).reshape(self.ny, self.nv),
        )

    def _sensory_error(self, y: Array, gx: Array, gv: Array) -> Array:
        """eps_y = y~ - g~, g~_0 = g(x, v), g~_i = g_x x^(i) + g_v v^(i) for i > 0."""
        x, v, nd = self.x, self.v, self._nd
        gt = x @ gx.T
        gt[:nd] += v[:nd] @ gv.T
        gt[0] = self.g(x[0], v[0])
        return (y - gt).ravel()

    def _errors(
        self, y: Array, fx: Array, fv: Array, gx: Array, gv: Array
    ) -> tuple[Array, Array, Array, Array]:
        """Generalised errors eps_y, eps_x, eps_v at the Jacobians f_x, f_v, g_x, g_v, and
        the states' top-order motion f~_(n-1) (for the closed flow)."""
        x, v, nd = self.x, self.v, self._nd
        eps_y = self._sensory_error(y, gx, gv)
        # Higher orders linearised at order 0: f~_i = f_x x^(i) + f_v v^(i).
        ft = x @ fx.T
        ft[:nd] += v[:nd] @ fv.T
        ft[0] = self.f(x[0], v[0])
        Dx = np.zeros_like(x)
        Dx[:-1] = x[1:]
        if self.closed_motion:
            Dx[-1] = ft[-1]  # (D~ x~)_(n-1) = f~_(n-1): eps_x^(n-1) = 0
        eps_x = (Dx - ft).ravel()
        eps_v = (v - self.eta).ravel()
        return eps_y, eps_x, eps_v, ft[-1]

    def _error_jacobians(self, fx: Array, fv: Array, gx: Array, gv: Array) -> tuple[Array, Array]:
        """d eps_y / du = -[I (x) g_x, I (x) g_v], d eps_x / du = [D - I (x) f_x, -I (x) f_v]
        (its top-order rows 0 with closed_motion).

        Cached: constant Jacobians (a linear model) give the same blocks every step, so
        they are rebuilt only when f_x, f_v, g_x or g_v change. The cached arrays are
        read-only by contract (nothing here writes into Ey or Ex).
        """
        key = b"".join(J.tobytes() for J in (fx, fv, gx, gv))
        if key == self._jac_key:
            return self._jac_blocks
        n, nx, nv, ny, nd = self.n, self.nx, self.nv, self.ny, self._nd
        # Jacobians: block diagonal in the orders, plus D for eps_x.
        Ey = np.zeros((n * ny, self.nu))
        Ex = np.zeros((n * nx, self.nu))
        Ex[:, : n * nx] = self._Dx
        for i in range(n):
            Ey[i * ny : (i + 1) * ny, i * nx : (i + 1) * nx] = -gx
            Ex[i * nx : (i + 1) * nx, i * nx : (i + 1) * nx] -= fx
        for i in range(nd):
            col = n * nx + i * nv
            Ey[i * ny : (i + 1) * ny, col : col + nv] = -gv
            Ex[i * nx : (i + 1) * nx, col : col + nv] = -fv
        if self.closed_motion:
            # d eps_x^(n-1) / du = d f~_(n-1) / du - d f~_(n-1) / du = 0.
            Ex[(n - 1) * nx :] = 0.0
        self._jac_key, self._jac_blocks = key, (Ey, Ex)
        return Ey, Ex

    def _closed_shift(self, fx: Array, fv: Array) -> Array:
        """D~: the states' top-order row of D replaced by the Jacobian [f_x, f_v] of
        f~_(n-1) = f_x x^(n-1) + f_v v^(n-1) (f(x, v) at n = 1), in the columns of x^(n-1)
        and v^(n-1) (the causes' column only where they have that order, n - 1 < d)."""
        n, nx, nv = self.n, self.nx, self.nv
        top = slice((n - 1) * nx, n * nx)
        Du = self.Du.copy()
        Du[top, top] = fx
        if n - 1 < self._nd:
            col = n * nx + (n - 1) * nv
            Du[top, col : col + nv] = fv
        return Du

    def _linearise(self, Ey: Array, Ex: Array, fx: Array, fv: Array) -> _Linearisation:
        """EyPy = Ey' Pi_y, ExPx = Ex' Pi_x, H = -(EyPy Ey + ExPx Ex + Pi_v) (Pi_v on the
        causes' block) and J = D + H (D~ with closed_motion).

        With ``cache``, kept for a few (f_x, f_v, g_x, g_v, Pi_y, Pi_x, Pi_v), compared by
        their bytes (fixed shapes: the concatenation is unambiguous): a linear model whose
        precisions stay the same, or switch between a few values, recomputes none of it.
        """
        key = b""
        if self.cache:
            # _error_jacobians has just set _jac_key to the bytes of f_x, f_v, g_x, g_v.
            key = b"".join(
                (self._jac_key, self.Pi_y.tobytes(), self.Pi_x.tobytes(), self.Pi_v.tobytes())
            )
            lin = self._lin.get(key)
            if lin is not None:
                self._lin.move_to_end(key)
                return lin
        i = self.n * self.nx
        EyPy = Ey.T @ self.Pi_y
        ExPx = Ex.T @ self.Pi_x
        H = -(EyPy @ Ey + ExPx @ Ex)
        H[i:, i:] -= self.Pi_v
        Du = self._closed_shift(fx, fv) if self.closed_motion else self.Du
        lin = _Linearisation(EyPy, ExPx, H, Du + H)
        if self.cache:
            self._lin[key] = lin
            if len(self._lin) > 4:
                self._lin.popitem(last=False)
        return lin

    def step(self, y: Array, eta: Array | None = None, y_tilde: Array | None = None) -> Array:
        """Integrate one sample y (ny,) over dt; return the posterior mean of x (nx,).

        Joint system [y~, u]: d/dt [y~, u] = [D y~, D u + dF/du] (D~ u with closed_motion)
        with Jacobian J = [[D, 0], [-Ey' Pi_y, D + d2F/du2]],
        d2F/du2 = -(Ey' Pi_y Ey + Ex' Pi_x Ex + Pi_v) (Gauss-Newton; Ey, Ex the Jacobians of
        eps_y, eps_x wrt u; D~ in the u block with closed_motion), integrated as
        du = (expm(dt J) - I) J^-1 flow. Since y~ only shifts (y~(t) = expm(t D) y~(0), a
        polynomial in t), its block enters the exponential as n polynomial forcing terms
        instead of n * ny rows: expm of a (n nx + d nv + n)-square matrix.

        y_tilde (n, ny), optional: generalised data given directly where finite (e.g. a
        sense whose motion is estimated elsewhere); the rest is embedded from the samples.
        """
        if eta is not None:
            self.set_eta(eta)
        n, nx = self.n, self.nx
        self.y = self.embed(y)
        if y_tilde is not None:
            # Given generalised data (n, ny; NaN: embed that entry from the samples).
            given = np.asarray(y_tilde, dtype=float).reshape(n, self.ny)
            known = np.isfinite(given)
            self.y[known] = given[known]
        # Start at t - dt: the sensations' polynomial there; the posterior from last step.
        y0 = self._back @ self.y
        fx, fv, gx, gv = self._jacobians(self.x[0], self.v[0])
        Ey, Ex = self._error_jacobians(fx, fv, gx, gv)
        lin = self._linearise(Ey, Ex, fx, fv)
        # J constant (a linear model, fixed precisions): one set of phi-matrices for all
        # the steps, and the rest of the step one compiled kernel.
        M = self.phi_cache.matrices(lin.J, self.dt, n) if self.cache else None
        if M is not None:
            u, eps_y, F = self._compiled_step(y0, fx, fv, gx, gv, lin, M)
        else:
            u, eps_y, F = self._numpy_step(y0, fx, fv, gx, gv, lin)
        self.x = u[: n * nx].reshape(n, nx)
        self.v = u[n * nx :].reshape(self.d, self.nv)
        self._H = lin.H
        self._lin_now = lin if self.cache else None
        self._cov = None
        self.eps_y = eps_y
        self.F = F
        return self.x[0].copy()

    def _compiled_step(
        self, y0: Array, fx: Array, fv: Array, gx: Array, gv: Array, lin: _Linearisation, M: Array
    ) -> tuple[Array, Array, float]:
        """(u + du, eps_y, F) by :func:`gf_kernels.cached_step`, the arithmetic of
        :meth:`_numpy_step` with du = M @ forcing from the cached phi-matrices M."""
        x0, v0 = self.x[0], self.v[0]
        return gf_kernels.cached_step(
            _c64(self.x),
            _c64(self.v),
            self.eta,
            y0,
            _c64(fx),
            _c64(fv),
            _c64(gx),
            _c64(gv),
            _c64(np.asarray(self.f(x0, v0), dtype=float).reshape(self.nx)),
            _c64(np.asarray(self.g(x0, v0), dtype=float).reshape(self.ny)),
            lin.EyPy,
            lin.ExPx,
            _c64(self.Pi_y),
            self.Pi_x,
            self.Pi_v,
            self.Du,
            M,
            self.closed_motion,
        )

    def _numpy_step(
        self, y0: Array, fx: Array, fv: Array, gx: Array, gv: Array, lin: _Linearisation
    ) -> tuple[Array, Array, float]:
        """(u + du, eps_y, F): the errors at the start u, the flow dF/du, the forcing and
        du = forced_increment(J, forcing, dt) (see :meth:`step`)."""
        n, nx = self.n, self.nx
        eps_y, eps_x, eps_v, f_top = self._errors(y0, fx, fv, gx, gv)
        EyPy, ExPx = lin.EyPy, lin.ExPx
        Pv_ev = self.Pi_v @ eps_v
        dF = -(EyPy @ eps_y + ExPx @ eps_x)
        dF[n * nx :] -= Pv_ev
        u = self.mu
        Du_u = self.Du @ u
        if self.closed_motion:
            Du_u[(n - 1) * nx : n * nx] = f_top  # (D~ u)_(n-1) = f~_(n-1)
        # Forcing of u: its flow at the start, then the sensations' motion
        # y~(t) - y~(0) = sum_k t^k / k! D^k y~(0), entering through -Ey' Pi_y.
        forcing = self._forcing
        forcing[:, 0] = Du_u + dF
        if n > 1:
            # Columns D^k y~(0), k = 1..n-1: the orders shifted up by k.
            shifted = np.zeros((n, self.ny, n - 1))
            for k in range(1, n):
                shifted[: n - k, :, k - 1] = y0[k:]
            forcing[:, 1:] = -EyPy @ shifted.reshape(-1, n - 1)
        u = u + forced_increment(lin.J, forcing, self.dt)
        F = -0.5 * float(eps_y @ self.Pi_y @ eps_y + eps_x @ self.Pi_x @ eps_x + eps_v @ Pv_ev)
        return u, eps_y, F

    def action(self) -> Array:
        """Update and return the action a by da/dt = -dy~/da' Pi_y eps_y - Pi_a a.

        Uses the sensory prediction error at the current posterior and the newest y~
        (so call it after :meth:`step`); one local-linearisation step of action_dt with
        Jacobian -(dy~/da' Pi_y dy~/da + Pi_a), the sensations' assumed linear response.
        """
        if self.dy_da is None:
            raise ValueError("no sensory effect of action (dy_da) was declared")
        x, v = self.x[0], self.v[0]
        dg_dx, dg_dv = self._jac[2:]
        gx = dg_dx(x, v) if dg_dx else numerical_jacobian(self.g, x, v, 0)
        gv = dg_dv(x, v) if dg_dv else numerical_jacobian(self.g, x, v, 1)
        gx = np.asarray(gx, dtype=float).reshape(self.ny, self.nx)
        gv = np.asarray(gv, dtype=float).reshape(self.ny, self.nv)
        G = self.dy_da
        if self.cache:
            g0 = np.asarray(self.g(x, v), dtype=float).reshape(self.ny)
            flow, J = gf_kernels.action_flow(
                _c64(self.x), _c64(self.v), self.y, _c64(gx), _c64(gv), _c64(g0), G,
                _c64(self.Pi_y), self.Pi_a, _c64(self.a),
            )  # fmt: skip
        else:
            eps_y = self._sensory_error(self.y, gx, gv)
            GP = G.T @ self.Pi_y
            flow = -GP @ eps_y - self.Pi_a @ self.a
            J = -(GP @ G) - self.Pi_a
        if self.cache and J.size > 1:
            # da = action_dt phi_1(action_dt J) flow, the phi-matrix cached like the step's.
            self.a = self.a + self.phi_cache.increment(J, flow[:, None], self.action_dt)
        else:
            self.a = self.a + local_linear_step(flow, J, self.action_dt)
        return self.a.copy()


def _c64(a: Array) -> Array:
    """a as a writable, C-contiguous float64 array (itself when it is one already): the
    one argument type the compiled kernels are built for."""
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")
