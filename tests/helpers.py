"""Shared test helpers: random systems, a linear test plant, and NumPy/SciPy references
written independently of the library (augmented model (2.2), its Kalman gain (2.63),
an explicit simulation loop, the one OSQP wrapper, and an explicit-loop ILMPC/PTP ILMPC
written from (2.28)–(2.43), (2.60)–(2.62), (4.17)–(4.33))."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

import jilmpc as jl
from jilmpc_experiments import REGISTRY, fmt_value, thesis_rows


class LinearTestPlant(jl.AbstractPlant):
    """x(t+1) = A x + B u + w(t) + Bd d_k(t), y = C x + d (+ σ·N(0, 1) measurement noise per
    sample and batch), x(0) = 0; w (N, n_x) defaults to zeros, d (n_y,) to zeros. With
    ``Bd`` (n_x, n_d) and ``dm`` (K+1, N+1, n_d) the plant has n_d measured disturbances:
    batch k (0 = the zero-input batch) sees d_k(t) = dm[k, t] (the last row for k > K)."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    w: jax.Array
    d: jax.Array
    Bd: jax.Array
    dm: jax.Array
    sigma: float
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, A, B, C, N, *, w=None, d=None, sigma=0.0, dt=1.0, Bd=None, dm=None):
        self.A, self.B, self.C = (jnp.asarray(M, float) for M in (A, B, C))
        self.N, self.n_u, self.n_y, self.dt = int(N), self.B.shape[1], self.C.shape[0], dt
        self.w = jnp.zeros((self.N, self.A.shape[0])) if w is None else jnp.asarray(w, float)
        self.d = jnp.zeros(self.n_y) if d is None else jnp.asarray(d, float)
        if (Bd is None) != (dm is None):
            raise ValueError("give both Bd and dm (measured disturbances) or neither")
        self.Bd = jnp.zeros((self.A.shape[0], 0)) if Bd is None else jnp.asarray(Bd, float)
        self.n_d = self.Bd.shape[1]
        self.dm = jnp.zeros((1, self.N + 1, 0)) if dm is None else jnp.asarray(dm, float)
        self.sigma = sigma

    def reset(self, key, k):
        noise = self.sigma * jax.random.normal(key, (self.N + 1, self.n_y))
        return jnp.zeros(self.A.shape[0]), noise, self.dm[jnp.minimum(k, self.dm.shape[0] - 1)]

    def output(self, s, t):
        y = self.C @ s[0] + self.d
        return y + s[1][t], y

    def measured_disturbance(self, s, t):
        return s[2][t]

    def step(self, s, u, t):
        return self.A @ s[0] + self.B @ u + self.w[t] + self.Bd @ s[2][t], s[1], s[2]


def random_model(rng, nx=2, nu=1, ny=1):
    """A well-damped random (A, B, C): diagonal poles in [0.3, 0.85] plus small coupling."""
    A = np.diag(rng.uniform(0.3, 0.85, nx)) + 0.05 * rng.standard_normal((nx, nx))
    return A, rng.standard_normal((nx, nu)), rng.standard_normal((ny, nx))


def random_stable(rng, n, m, q, rho=0.8):
    """A random (A, B, C) with spectral radius ρ(A) = rho."""
    A = rng.normal(size=(n, n))
    A *= rho / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, m)), rng.normal(size=(q, n))


def model_pair(seed, n_x, n_u, n_y, mismatch=0.15):
    """(plant, model), two ``jl.StateSpace`` (dt = 1) of the same sizes for plant–model
    mismatch tests: the plant is ``random_model(default_rng(seed), n_x, n_u, n_y)``; the
    model multiplies every entry of the plant's A, B, C by its own 1 + mismatch·U(−1, 1),
    and divides A by 1 + mismatch, so no entry of its A grows in magnitude. Both A have
    spectral radius < 1 (asserted: a seed that breaks it is a test-data error)."""
    rng = np.random.default_rng(seed)
    A, B, C = random_model(rng, n_x, n_u, n_y)

    def perturb(M):
        return M * (1 + mismatch * rng.uniform(-1, 1, M.shape))

    Am, Bm, Cm = perturb(A) / (1 + mismatch), perturb(B), perturb(C)
    for name, M in (("plant", A), ("model", Am)):
        rho = np.max(np.abs(np.linalg.eigvals(M)))
        assert rho < 1, f"model_pair(seed={seed}): {name} ρ(A) = {rho:.3f} ≥ 1"
    return jl.StateSpace(A, B, C), jl.StateSpace(Am, Bm, Cm)


def abc(sys):
    """(A, B, C) of a StateSpace as float64 NumPy arrays."""
    return tuple(np.asarray(M, float) for M in (sys.A, sys.B, sys.C))


def augment(A, B, C):
    """Incremental model (2.2) written out: [[A, B], [0, I]], [B; I], [C, 0]."""
    nx, nu = B.shape
    ny = C.shape[0]
    Aa = np.block([[A, B], [np.zeros((nu, nx)), np.eye(nu)]])
    Ba = np.vstack([B, np.eye(nu)])
    Ca = np.hstack([C, np.zeros((ny, nu))])
    return Aa, Ba, Ca


def kalman(A, B, C, q=0.1, rn=1e-2):
    """Steady-state gain (2.63) of the augmented model by scipy's DARE: state-noise
    covariance W = q I (or the matrix q, (n_x + n_u)²), R_n = rn I (or the matrix rn);
    K = X Cᵀ(C X Cᵀ + R_n)⁻¹ with X the prior covariance."""
    Aa, _, Ca = augment(A, B, C)
    Wq = q * np.eye(Aa.shape[0]) if np.ndim(q) == 0 else np.asarray(q, float)
    Rn = rn * np.eye(Ca.shape[0]) if np.ndim(rn) == 0 else np.asarray(rn, float)
    X = sla.solve_discrete_are(Aa.T, Ca.T, Wq, Rn)
    return X @ Ca.T @ np.linalg.inv(Ca @ X @ Ca.T + Rn)


def simulate_np(A, B, C, u, Gamma=None, w=None, v=None):
    """Explicit loop: y(0..N) of x(t+1) = A x + B u + Γ w, y = C x + v, x(0) = 0."""
    N = u.shape[0]
    x = np.zeros(A.shape[0])
    y = np.zeros((N + 1, C.shape[0]))
    for t in range(N + 1):
        y[t] = C @ x + (0 if v is None else v[t])
        if t < N:
            x = A @ x + B @ u[t] + (0 if w is None else Gamma @ w[t])
    return y


def markov_np(A, B, C, L):
    """Markov parameters C Aⁱ B, i = 0..L−1, by matrix powers: (L, n_y, n_u)."""
    return np.stack([C @ np.linalg.matrix_power(A, i) @ B for i in range(L)])


def osqp_solve(P, q, A=None, lo=None, hi=None, *, eps=1e-11):
    """min ½xᵀPx + qᵀx s.t. lo ≤ Ax ≤ hi by OSQP (tolerances eps, polished, 10⁶ iterations
    at most); asserts that OSQP reports "solved" and returns (x, y) (y: the row multipliers)."""
    P = np.asarray(P, float)
    n = P.shape[0]
    if A is None:
        A, lo, hi = np.zeros((0, n)), np.zeros(0), np.zeros(0)
    prob = osqp.OSQP()
    prob.setup(sp.csc_matrix(np.triu(P)), np.asarray(q, float), sp.csc_matrix(np.asarray(A, float)),
               np.asarray(lo, float), np.asarray(hi, float), eps_abs=eps, eps_rel=eps,
               max_iter=1_000_000, polishing=True, verbose=False)
    res = prob.solve(raise_error=False)
    assert res.info.status == "solved", f"OSQP: {res.info.status}"
    return np.asarray(res.x), np.asarray(res.y)


def _quadratic(fun, n):
    """(a, M) of an affine map x ↦ fun(x) = a + M x (n inputs), by evaluation at 0 and eᵢ."""
    a = np.asarray(fun(np.zeros(n)), float)
    M = np.stack([np.asarray(fun(np.eye(n)[i]), float) - a for i in range(n)], axis=1)
    return a, M.reshape(a.shape[0], n)


class ILMPCReference:
    """ILMPC / PTP ILMPC written from the thesis equations with explicit loops, for tests.

    Every quantity is built another way than in ``jilmpc.controllers.ilmpc``: the
    horizons are shrunk explicitly, p_t = min(p, N−t), m_t = min(m, N−t) (2.25); the
    prediction (2.28)/(2.60)/(4.17) is a loop over the augmented model (2.2), [[A, B], [0, I]],
    started at Δx̂_k(t|t) and driven by Δδu (zero after m_t, so Δu is held) and by the
    measured-disturbance difference Δd_k(t+i) = d_k(t) − d_{k−1}(t+i) for i < p_d (zero
    after, (2.61)–(2.62)); each cost term of

        ½‖r − ŷ‖²_Q̃ + ½‖u^m‖²_S + ½‖δu^m‖²_R + ½‖Δu^m‖²_P + ½‖Δδu^m‖²_W + ½‖ε‖²_E

    (Q̃: Q on the reference points only, (4.20)) is an affine residual read off by
    evaluation, and the QP in (Δu^m, ε) with explicit slacks, y_lo − ε ≤ ŷ ≤ y_hi + ε,
    ε ≥ 0, and hard u, δu, Δu rows (2.43)/(4.29) is solved by OSQP. The observer is the
    batch-difference filter (2.34) (``L=None``) or the ILO (4.31)–(4.33) with gain L.

    ``run(Y, U, D)`` recomputes every u_k(t) of batches 1..K from a recorded history
    (measured outputs Y (K+1, N+1, n_y), inputs U (K+1, N, n_u), measured disturbances
    D (K+1, N+1, n_d), batch 0 first with U[0] = 0), so the comparison is per step and
    errors do not compound.
    """

    def __init__(self, A, B, C, K, r, *, mask=None, p, m, pd=1, Bd=None, L=None, Q=1.0, S=0.0,
                 R=0.0, P=0.0, W=0.0, E=100.0, u_bounds=None, du_bounds=None, Du_bounds=None,
                 y_bounds=None):
        self.Aa, self.Ba, self.Ca = augment(A, B, C)
        nx, nu = B.shape
        ny = C.shape[0]
        Bd = np.zeros((nx, 0)) if Bd is None else np.asarray(Bd, float)
        self.Bda = np.vstack([Bd, np.zeros((nu, Bd.shape[1]))])
        self.K, self.L = np.asarray(K, float), None if L is None else np.asarray(L, float)
        self.r = np.asarray(r, float).reshape(-1, ny)
        self.N = self.r.shape[0]
        self.mask = np.ones_like(self.r) if mask is None else np.asarray(mask, float)
        self.p, self.m, self.pd, self.nu, self.ny = p, m, pd, nu, ny

        def mat(w, n):
            w = np.asarray(w, float)
            return w * np.eye(n) if w.ndim == 0 else (np.diag(w) if w.ndim == 1 else w)

        self.Q, self.S, self.R = mat(Q, ny), mat(S, nu), mat(R, nu)
        self.P, self.W, self.E = mat(P, nu), mat(W, nu), np.broadcast_to(np.asarray(E, float), (ny,))
        self.bounds = {}
        for name, b, n in (("u", u_bounds, nu), ("du", du_bounds, nu), ("Du", Du_bounds, nu),
                           ("y", y_bounds, ny)):
            if b is not None:
                self.bounds[name] = tuple(np.broadcast_to(np.asarray(v, float), (n,)) for v in b)

    # ---- observers
    def _kalman(self, y, x_pred):
        return x_pred + self.K @ (y - self.Ca @ x_pred)

    def _ilo_batch(self, y, u, d, v):
        """x̂_k(t|t), t = 0..N, of (4.31): x̂(0|0) = K y(0); then predict with δu_k(t−1) and
        d_k(t−1), correct with y_k(t), subtract v_k(t−1)."""
        xs = [self.K @ y[0]]
        for t in range(1, self.N + 1):
            du = u[t - 1] - (u[t - 2] if t >= 2 else 0.0)
            pred = self.Aa @ xs[-1] + self.Ba @ du + self.Bda @ d[t - 1]
            xs.append(self._kalman(y[t], pred) - v[t - 1])
        return np.array(xs)

    def _estimates(self, Y, U, D):
        """Δx̂_k(t|t), (K, N+1, n_x) for batches 1..K."""
        Kb, N = Y.shape[0] - 1, self.N
        out = np.zeros((Kb, N + 1, self.Aa.shape[0]))
        if self.L is None:  # (2.34) on batch differences, Δx̂(0|−1) = 0
            for k in range(1, Kb + 1):
                dY, dU, dD = Y[k] - Y[k - 1], U[k] - U[k - 1], D[k] - D[k - 1]
                x = self._kalman(dY[0], np.zeros(self.Aa.shape[0]))
                out[k - 1, 0] = x
                for t in range(1, N + 1):
                    ddu = dU[t - 1] - (dU[t - 2] if t >= 2 else 0.0)
                    x = self._kalman(dY[t], self.Aa @ x + self.Ba @ ddu + self.Bda @ dD[t - 1])
                    out[k - 1, t] = x
            return out
        v = np.zeros((N, self.Aa.shape[0]))  # v_0 = 0 (batch 0)
        xh_prev = None
        for k in range(Kb + 1):
            xh = self._ilo_batch(Y[k], U[k], D[k], v)
            if k >= 1:
                out[k - 1] = xh - xh_prev
            v = v - (Y[k][1:] - xh[1:] @ self.Ca.T) @ self.L.T   # (4.33)
            xh_prev = xh
        return out

    # ---- one step
    def qp(self, t, dx, y_prev, u_prev, d_prev, u_cur, d_cur):
        """The QP of time t of batch k in z = [Δu^{m_t}; ε^{p_t}] (ε only with y bounds):
        a dict with H, f (½zᵀHz + fᵀz), A, lo, hi (lo ≤ Az ≤ hi; ±inf where one-sided),
        m_t, p_t, and the prediction ŷ(t+1..t+p_t) = y0 + Yz z (y0 (p_t n_y,), Yz
        (p_t n_y, n_z)). Arguments as for :meth:`step`."""
        N, nu, ny = self.N, self.nu, self.ny
        pt, mt = min(self.p, N - t), min(self.m, N - t)
        u_last = u_cur[t - 1] if t >= 1 else np.zeros(nu)               # u_k(t−1)
        Du_last = (u_cur[t - 1] - u_prev[t - 1]) if t >= 1 else np.zeros(nu)   # Δu_k(t−1)
        ysoft = "y" in self.bounds
        nz = mt * nu + (pt * ny if ysoft else 0)

        def dus(x):
            return x[:mt * nu].reshape(mt, nu)                            # Δu(t..t+m_t−1)

        def predict(x):
            Du = dus(x)
            s, prev, ys = dx.copy(), Du_last, []
            for j in range(pt):
                ddu = Du[j] - prev if j < mt else np.zeros(nu)
                if j < mt:
                    prev = Du[j]
                dd = d_cur[t] - d_prev[t + j] if j < self.pd else np.zeros(self.Bda.shape[1])
                s = self.Aa @ s + self.Ba @ ddu + self.Bda @ dd
                ys.append(y_prev[t + j + 1] + self.Ca @ s)
            return np.array(ys)                                           # (p_t, n_y)

        def u_m(x):
            return u_prev[t:t + mt] + dus(x)

        def du_m(x):
            um = u_m(x)
            return np.diff(np.vstack([u_last, um]), axis=0)

        def Ddu_m(x):
            return np.diff(np.vstack([Du_last, dus(x)]), axis=0)

        H, f = np.zeros((nz, nz)), np.zeros(nz)

        def add(fun, Wm):
            nonlocal H, f
            a, M = _quadratic(lambda x: fun(x).reshape(-1), nz)
            H = H + M.T @ Wm @ M
            f = f + M.T @ Wm @ a

        z = self.mask[t:t + pt].reshape(-1)
        add(lambda x: self.r[t:t + pt] - predict(x), np.kron(np.eye(pt), self.Q) * np.outer(z, z))
        add(u_m, np.kron(np.eye(mt), self.S))
        add(du_m, np.kron(np.eye(mt), self.R))
        add(dus, np.kron(np.eye(mt), self.P))
        add(Ddu_m, np.kron(np.eye(mt), self.W))
        if ysoft:
            add(lambda x: x[mt * nu:], np.diag(np.tile(self.E, pt)))
        rows, lo, hi = [np.zeros((0, nz))], [np.zeros(0)], [np.zeros(0)]

        def con(fun, lb, ub, reps):
            a, M = _quadratic(lambda x: fun(x).reshape(-1), nz)
            rows.append(M)
            lo.append(np.tile(lb, reps) - a)
            hi.append(np.tile(ub, reps) - a)

        for name, fun in (("u", u_m), ("du", du_m), ("Du", dus)):
            if name in self.bounds:
                con(fun, *self.bounds[name], mt)
        if ysoft:
            ylo, yhi = self.bounds["y"]
            big = np.full(ny, np.inf)
            eps = lambda x: x[mt * nu:].reshape(pt, ny)  # noqa: E731
            con(lambda x: predict(x) - eps(x), -big, yhi, pt)   # ŷ − ε ≤ y_hi
            con(lambda x: predict(x) + eps(x), ylo, big, pt)    # ŷ + ε ≥ y_lo
            con(eps, np.zeros(ny), big, pt)                     # ε ≥ 0
        y0, Yz = _quadratic(lambda x: predict(x).reshape(-1), nz)
        return dict(H=H, f=f, A=np.vstack(rows), lo=np.concatenate(lo), hi=np.concatenate(hi),
                    m_t=mt, p_t=pt, y0=y0, Yz=Yz)

    def step(self, t, dx, y_prev, u_prev, d_prev, u_cur, d_cur, *, moves=False):
        """u_k(t) and the max slack at time t of batch k: dx = Δx̂_k(t|t); y_prev, u_prev,
        d_prev the previous batch's (N+1, n_y), (N, n_u), (N+1, n_d); u_cur the current
        batch's inputs (row τ < t used), d_cur (N+1, n_d) (row t used). ``moves=True``
        also returns the whole optimal Δu^m (m_t, n_u)."""
        q = self.qp(t, dx, y_prev, u_prev, d_prev, u_cur, d_cur)
        nu, mt = self.nu, q["m_t"]
        if q["A"].shape[0]:
            x, _ = osqp_solve(q["H"], q["f"], q["A"], q["lo"], q["hi"])
        else:
            x = -np.linalg.solve(q["H"], q["f"])
        slack = float(np.max(x[mt * nu:])) if "y" in self.bounds else 0.0
        if moves:
            return u_prev[t] + x[:nu], slack, x[:mt * nu].reshape(mt, nu)
        return u_prev[t] + x[:nu], slack

    def run(self, Y, U, D=None):
        """(u (K, N, n_u), slack (K, N)) of batches 1..K recomputed from the history."""
        Y, U = np.asarray(Y, float), np.asarray(U, float)
        Kb = Y.shape[0] - 1
        D = np.zeros((Kb + 1, self.N + 1, 0)) if D is None else np.asarray(D, float)
        dX = self._estimates(Y, U, D)
        u_ref = np.zeros((Kb, self.N, self.nu))
        sl = np.zeros((Kb, self.N))
        for k in range(1, Kb + 1):
            for t in range(self.N):
                u_ref[k - 1, t], sl[k - 1, t] = self.step(t, dX[k - 1, t], Y[k - 1], U[k - 1],
                                                          D[k - 1], U[k], D[k])
        return u_ref, sl


def lifted_np(sys, N):
    """Lifted (G, F) of (1.12)/(2.19) by explicit loops: block (i, j) of G (N n_y, N n_u) is
    C A^{i−j} B for i ≥ j (y(i+1) from u(j)), F = [C A; …; C A^N] (N n_y, n_x)."""
    A, B, C = (np.asarray(M, float) for M in (sys.A, sys.B, sys.C))
    ny, nu = C.shape[0], B.shape[1]
    G = np.zeros((N * ny, N * nu))
    for i in range(N):
        for j in range(i + 1):
            G[i * ny:(i + 1) * ny, j * nu:(j + 1) * nu] = C @ np.linalg.matrix_power(A, i - j) @ B
    F = np.vstack([C @ np.linalg.matrix_power(A, i + 1) for i in range(N)])
    return G, F


def difference_np(N, nu):
    """δu = D u (δu(t) = u(t) − u(t−1), u(−1) = 0) as an (N n_u, N n_u) loop-built matrix."""
    D = np.eye(N * nu)
    for t in range(1, N):
        for i in range(nu):
            D[t * nu + i, (t - 1) * nu + i] = -1.0
    return D


def extraction_np(times, ny, N):
    """Z of (4.7): one row per point, picking y_i(t) (lifted row (t−1) n_y + i) from y(1..N),
    time-major (ordered by t, then by output)."""
    rows = sorted((t - 1) * ny + i for i, ts in enumerate(times) for t in ts)
    Z = np.zeros((len(rows), N * ny))
    for a, b in enumerate(rows):
        Z[a, b] = 1.0
    return Z


def ilmpc_closed_loop(ref, A, B, C, n_batches):
    """ILMPCReference ``ref`` in closed loop with the noise-free plant x(t+1) = A x + B u,
    y = C x, x(0) = 0, batch 0 at u ≡ 0 (no measured disturbance): every u_k(t) from
    ``ref.step`` with Δx̂_k(t|t) recomputed from the data so far. Returns Y (K+1, N+1, n_y),
    U (K+1, N, n_u), batch 0 first."""
    N, nu = ref.N, ref.nu
    Y = np.zeros((n_batches + 1, N + 1, C.shape[0]))
    U = np.zeros((n_batches + 1, N, nu))
    D = np.zeros((n_batches + 1, N + 1, 0))
    Y[0] = simulate_np(A, B, C, U[0])
    for k in range(1, n_batches + 1):
        x = np.zeros(A.shape[0])
        for t in range(N + 1):
            Y[k, t] = C @ x
            if t == N:
                break
            dx = ref._estimates(Y[:k + 1], U[:k + 1], D[:k + 1])[k - 1, t]
            U[k, t] = ref.step(t, dx, Y[k - 1], U[k - 1], D[k - 1], U[k], D[k])[0]
            x = A @ x + B @ U[k, t]
    return Y, U


def jaxpr_eqns(jaxpr, skip=()):
    """Every equation of a jaxpr and of the jaxprs inside its equations (a cond's branches,
    a loop's body, a pjit's call), depth first; not inside equations whose primitive is
    named in ``skip`` (e.g. ``("cond", "while", "scan")``: the equations outside control
    flow)."""
    for eqn in jaxpr.eqns:
        yield eqn
        if eqn.primitive.name in skip:
            continue
        for v in eqn.params.values():
            for sub in (v if isinstance(v, tuple | list) else (v,)):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    yield from jaxpr_eqns(sub.jaxpr, skip)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    yield from jaxpr_eqns(sub, skip)


def compilation_cache_env():
    """Environment variables that give a subprocess (an xdist run's notebook kernel, a
    jax.distributed worker) this run's XLA disk cache (root conftest.py), every program
    cached; empty when the run has no cache."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache:
        return {}
    return {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}


def assert_thesis_rows_resolve(name, results, absent=()):
    """Every registered thesis number of experiment ``name`` has a value in ``results`` (its
    report row is not the missing marker), except rows whose quantity is in ``absent`` (what
    a quick configuration does not compute); returns the number of rows."""
    rows = thesis_rows(REGISTRY[name], results)
    missing = {q for q, _, v, _ in rows if v == fmt_value(None)}
    assert missing <= set(absent), f"{name}: no value for {sorted(missing - set(absent))}"
    return len(rows)
