"""Shared test helpers: random systems, a linear test plant, and NumPy/SciPy references
written independently of the library (augmented model (2.2), its Kalman gain (2.63),
an explicit simulation loop)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

import jilmpc as jl


class LinearTestPlant(jl.AbstractPlant):
    """x(t+1) = A x + B u + w(t), y = C x + d (+ σ·N(0, 1) measurement noise per sample and
    batch), x(0) = 0; w (N, n_x) defaults to zeros, d (n_y,) to zeros."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    w: jax.Array
    d: jax.Array
    sigma: float
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, A, B, C, N, *, w=None, d=None, sigma=0.0, dt=1.0):
        self.A, self.B, self.C = (jnp.asarray(M, float) for M in (A, B, C))
        self.N, self.n_u, self.n_y, self.n_d, self.dt = int(N), self.B.shape[1], self.C.shape[0], 0, dt
        self.w = jnp.zeros((self.N, self.A.shape[0])) if w is None else jnp.asarray(w, float)
        self.d = jnp.zeros(self.n_y) if d is None else jnp.asarray(d, float)
        self.sigma = sigma

    def reset(self, key, k):
        return jnp.zeros(self.A.shape[0]), self.sigma * jax.random.normal(key, (self.N + 1, self.n_y))

    def output(self, s, t):
        y = self.C @ s[0] + self.d
        return y + s[1][t], y

    def step(self, s, u, t):
        return self.A @ s[0] + self.B @ u + self.w[t], s[1]


def random_model(rng, nx=2, nu=1, ny=1):
    """A well-damped random (A, B, C): diagonal poles in [0.3, 0.85] plus small coupling."""
    A = np.diag(rng.uniform(0.3, 0.85, nx)) + 0.05 * rng.standard_normal((nx, nx))
    return A, rng.standard_normal((nx, nu)), rng.standard_normal((ny, nx))


def random_stable(rng, n, m, q, rho=0.8):
    """A random (A, B, C) with spectral radius ρ(A) = rho."""
    A = rng.normal(size=(n, n))
    A *= rho / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, m)), rng.normal(size=(q, n))


def augment(A, B, C):
    """Incremental model (2.2) written out: [[A, B], [0, I]], [B; I], [C, 0]."""
    nx, nu = B.shape
    ny = C.shape[0]
    Aa = np.block([[A, B], [np.zeros((nu, nx)), np.eye(nu)]])
    Ba = np.vstack([B, np.eye(nu)])
    Ca = np.hstack([C, np.zeros((ny, nu))])
    return Aa, Ba, Ca


def kalman(A, B, C, q=0.1, rn=1e-2):
    """Steady-state gain (2.63) of the augmented model with W = q I, R_n = rn I, by scipy's DARE."""
    Aa, _, Ca = augment(A, B, C)
    X = sla.solve_discrete_are(Aa.T, Ca.T, q * np.eye(Aa.shape[0]), rn * np.eye(Ca.shape[0]))
    return X @ Ca.T @ np.linalg.inv(Ca @ X @ Ca.T + rn * np.eye(Ca.shape[0]))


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
