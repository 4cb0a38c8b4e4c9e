"""ILMPC controller: the unified QP against the thesis's own formulations.

(a) unconstrained step = closed form (2.32)–(2.33) in Ch. 2 variables (Δδu), 1e-9;
(b) the masked shrinking horizon = the explicitly shrunk PTP problem (4.26)–(4.27)
    written with loops, all weights on, 1e-9;
(c) the constrained step = the explicit (2.41)–(2.43) QP with slack variables solved by
    OSQP (1e-10 tolerances, polished), 1e-5 (ADMM + polish tolerance of jl.qp);
(d) p0 = m0 = N, no noise: the converged error equals e* of (3.26) (numpy, independent)
    to 1e-8, and is < 1e-8 with R = 0 (Theorem 3.2), for random plant/model pairs.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl
import jilmpc.estimation
from jilmpc.controllers import ILMPC, ILMPCBatch, ILMPCMemory
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from helpers import LinearTestPlant, augment, kalman, osqp_solve, random_model


def loops_GF(Aa, Ba, Ca, p, m):
    """(2.29) with explicit loops and matrix powers."""
    ny, nu = Ca.shape[0], Ba.shape[1]
    G = np.zeros((p * ny, m * nu))
    for i in range(p):
        for j in range(m):
            if i >= j:
                G[i * ny:(i + 1) * ny, j * nu:(j + 1) * nu] = Ca @ np.linalg.matrix_power(Aa, i - j) @ Ba
    F = np.vstack([Ca @ np.linalg.matrix_power(Aa, i + 1) for i in range(p)])
    return G, F


def random_state(ctrl, t, rng, su=1.0, sy=1.0):
    """A consistent random memory (batch k−1) and in-batch state (batch k up to t−1)."""
    N, nu, ny, nx = ctrl.N, ctrl.n_u, ctrl.n_y, ctrl.n_x
    mem = ILMPCMemory(y=jnp.asarray(sy * rng.standard_normal((N + 1, ny))),
                      u=jnp.asarray(su * rng.standard_normal((N, nu))), d=jnp.zeros((N + 1, 0)),
                      qx=jnp.zeros((N, ctrl.n_z)), qy=jnp.zeros((ctrl.n_rows,)),
                      xh=jnp.zeros((0, nx)), v=jnp.zeros((0, nx)))
    ucur = su * rng.standard_normal((N, nu))
    ucur[t:] = 0.0
    du1 = ucur[t - 1] - np.asarray(mem.u)[t - 1] if t >= 1 else np.zeros(nu)
    du2 = ucur[t - 2] - np.asarray(mem.u)[t - 2] if t >= 2 else np.zeros(nu)
    bs = ILMPCBatch(y=jnp.zeros((N + 1, ny)), u=jnp.asarray(ucur), d=jnp.zeros((N + 1, 0)),
                    dx=jnp.asarray(rng.standard_normal(nx)), du1=jnp.asarray(du1),
                    du2=jnp.asarray(du2), u_last=jnp.asarray(ucur[t - 1] if t >= 1 else np.zeros(nu)),
                    qx=jnp.zeros((N, ctrl.n_z)), qy=jnp.zeros((2, ctrl.n_rows)), xh=jnp.zeros((0, nx)))
    y = sy * rng.standard_normal(ny)
    return mem, bs, y


@eqx.filter_jit
def jstep(runner, mem, bs, t, y):
    return runner.step(mem, bs, t, y, jnp.zeros(0))


def filt(ctrl, mem, bs, t, y):
    """(2.34) written out."""
    A, B, C, K = (np.asarray(a) for a in (ctrl.A, ctrl.B, ctrl.C, ctrl.K))
    pred = A @ np.asarray(bs.dx) + B @ (np.asarray(bs.du1) - np.asarray(bs.du2)) if t > 0 else np.zeros(A.shape[0])
    return pred + K @ (y - np.asarray(mem.y)[t] - C @ pred)


@pytest.mark.parametrize("nu,ny", [(1, 1), (2, 2)])
def test_unconstrained_equals_closed_form(nu, ny):
    """(a): δu_k(t) = δu_{k−1}(t) + H(e^p − FΔx̂), H = [I 0 …](GᵀQG + R)⁻¹GᵀQ (2.32)–(2.33)."""
    rng = np.random.default_rng(1 + nu)
    N, p0, m0 = 12, 6, 3
    A, B, C = random_model(rng, 3, nu, ny)
    Wc = 0.3 * np.eye(nu)  # Ch. 2's R on Δδu
    Qw = np.diag(rng.uniform(0.5, 2.0, ny))
    r = rng.standard_normal((N, ny))
    ctrl = ILMPC(StateSpace(A, B, C), reference=r, p=p0, m=m0, Q=Qw, W=Wc, K=kalman(A, B, C))
    runner = ctrl.prepare()
    Aa, Ba, Ca = augment(A, B, C)
    for t in (0, 3, 7, 10, 11):
        mem, bs, y = random_state(ctrl, t, rng)
        _, u, _ = jstep(runner, mem, bs, jnp.int32(t), jnp.asarray(y))
        p, m = min(p0, N - t), min(m0, N - t)
        G, F = loops_GF(Aa, Ba, Ca, p, m)
        Qb = np.kron(np.eye(p), Qw)
        Hbar = np.linalg.solve(G.T @ Qb @ G + np.kron(np.eye(m), Wc), G.T @ Qb)
        e_prev = (r - np.asarray(mem.y)[1:])[t:t + p].reshape(-1)
        dx = filt(ctrl, mem, bs, t, y)
        ddu = (Hbar @ (e_prev - F @ dx))[:nu]
        up = np.asarray(mem.u)
        du_prev_batch = up[t] - (up[t - 1] if t else 0.0)
        u_ref = np.asarray(bs.u_last) + du_prev_batch + ddu
        np.testing.assert_allclose(np.asarray(u), u_ref, rtol=0, atol=1e-9)


def test_masked_horizon_equals_explicit_shrunk_ptp():
    """(b): masked fixed-size problem = the explicitly shrunk (4.26)–(4.27) with Z^p(t+1)."""
    rng = np.random.default_rng(7)
    N, p0, m0, nu, ny = 10, 6, 4, 1, 2
    A, B, C = random_model(rng, 3, nu, ny)
    pts = [[(2, 1.0), (5, -0.5), (9, 0.3)], [(3, 0.2), (10, 1.0)]]
    Qw = np.array([[1.5, 0.2], [0.2, 0.8]])
    Sw, Rw, Pw, Ww = 0.05, 0.2, 0.1, 0.03
    ctrl = ILMPC(StateSpace(A, B, C), points=pts, N=N, p=p0, m=m0, Q=Qw, S=Sw, R=Rw, P=Pw, W=Ww,
                 K=kalman(A, B, C))
    runner = ctrl.prepare()
    Aa, Ba, Ca = augment(A, B, C)
    r = np.zeros((N, ny))
    z = np.zeros((N, ny))
    for i, pl in enumerate(pts):
        for tt, v in pl:
            r[tt - 1, i], z[tt - 1, i] = v, 1
    for t in (0, 2, 4, 5, 7, 9):
        mem, bs, y = random_state(ctrl, t, rng)
        _, u, _ = jstep(runner, mem, bs, jnp.int32(t), jnp.asarray(y))
        p, m = min(p0, N - t), min(m0, N - t)
        G, F = loops_GF(Aa, Ba, Ca, p, m)
        zp = z[t:t + p].reshape(-1)
        rows = [i for i in range(p * ny) if zp[i]]
        Zp = np.zeros((len(rows), p * ny))  # (4.8)
        for i, j in enumerate(rows):
            Zp[i, j] = 1.0
        Gt, Ft = Zp @ G, Zp @ F
        Qt = Zp @ np.kron(np.eye(p), Qw) @ Zp.T
        IL = np.eye(m * nu)
        for i in range(1, m):
            IL[i * nu:(i + 1) * nu, (i - 1) * nu:i * nu] = -np.eye(nu)
        Ia = np.zeros((m * nu, nu))
        Ia[:nu] = np.eye(nu)
        blk = lambda w, m=m: w * np.eye(m * nu)
        et = Zp @ (r - np.asarray(mem.y)[1:])[t:t + p].reshape(-1)
        um = np.asarray(mem.u)[t:t + m].reshape(-1)
        ul = np.asarray(bs.u_last)
        dup = np.asarray(bs.du1)
        dx = filt(ctrl, mem, bs, t, y)
        Hs = (IL.T @ Gt.T @ Qt @ Gt @ IL + blk(Sw) + IL.T @ blk(Rw) @ IL + blk(Pw)
              + IL.T @ blk(Ww) @ IL)
        f = (IL.T @ Gt.T @ Qt @ (Ft @ dx - Gt @ Ia @ dup - et) + blk(Sw) @ um
             + IL.T @ blk(Rw) @ IL @ um - IL.T @ blk(Rw) @ Ia @ ul - IL.T @ blk(Ww) @ Ia @ dup)
        du = -np.linalg.solve(Hs, f)[:nu]
        np.testing.assert_allclose(np.asarray(u), np.asarray(mem.u)[t] + du, rtol=0, atol=1e-9)


def test_points_everywhere_equal_full_reference():
    """A reference given as points at every time is exactly the full-reference ILMPC."""
    rng = np.random.default_rng(3)
    N, ny = 8, 2
    A, B, C = random_model(rng, 3, 2, ny)
    r = rng.standard_normal((N, ny))
    pts = [[(t + 1, float(r[t, i])) for t in range(N)] for i in range(ny)]
    kw = dict(p=5, m=3, Q=1.0, R=0.1, P=0.05, W=0.02, K=kalman(A, B, C))
    c1 = ILMPC(StateSpace(A, B, C), reference=r, **kw)
    c2 = ILMPC(StateSpace(A, B, C), points=pts, N=N, **kw)
    r1, r2 = c1.prepare(), c2.prepare()
    for t in (0, 4, 7):
        mem, bs, y = random_state(c1, t, rng)
        u1 = jstep(r1, mem, bs, jnp.int32(t), jnp.asarray(y))[1]
        u2 = jstep(r2, mem, bs, jnp.int32(t), jnp.asarray(y))[1]
        np.testing.assert_array_equal(np.asarray(u1), np.asarray(u2))


def test_constrained_equals_explicit_slack_qp():
    """(c): our soft-row QP in Δu = (2.41)–(2.43) in (Δδu, ε) with cumulative I_L, by OSQP."""
    rng = np.random.default_rng(11)
    N, p0, m0, nu, ny = 12, 6, 3, 1, 1
    A, B, C = random_model(rng, 2, nu, ny)
    Wc, Es = 0.1, 100.0
    ub, dub, Dub, yb = (-0.6, 0.7), (-0.25, 0.3), (-0.5, 0.4), (-0.2, 0.35)
    r = 0.5 * np.ones((N, 1))
    ctrl = ILMPC(StateSpace(A, B, C), reference=r, p=p0, m=m0, W=Wc, E=Es, u_bounds=ub,
                 du_bounds=dub, Du_bounds=Dub, y_bounds=yb, K=kalman(A, B, C))
    runner = ctrl.prepare()
    Aa, Ba, Ca = augment(A, B, C)
    n_active = 0
    for t in (0, 4, 8, 10, 11):
        mem, bs, y = random_state(ctrl, t, rng, su=0.2, sy=0.3)
        _, u, info = jstep(runner, mem, bs, jnp.int32(t), jnp.asarray(y))
        assert int(info.status) == 0
        p, m = min(p0, N - t), min(m0, N - t)
        G, F = loops_GF(Aa, Ba, Ca, p, m)
        ILc = np.tril(np.ones((m, m)))  # (2.39), n_u = 1
        Im = np.ones((m, 1))
        up = np.asarray(mem.u)[:, 0]
        ul = float(bs.u_last[0])
        dup = float(bs.du1[0])
        dprev = np.diff(np.concatenate([[0.0], up]))[t:t + m]  # δu_{k−1}^m(t)
        e_prev = (r - np.asarray(mem.y)[1:])[t:t + p, 0]
        ypr = np.asarray(mem.y)[1:][t:t + p, 0]
        dx = filt(ctrl, mem, bs, t, y)
        Hq = np.block([[G.T @ G + Wc * np.eye(m), np.zeros((m, p))], [np.zeros((p, m)), Es * np.eye(p)]])
        q = np.concatenate([G.T @ (F @ dx - e_prev), np.zeros(p)])
        Z = np.zeros((m, p))
        I = np.eye(m)
        Ecal = np.block([[-ILc, Z], [ILc, Z], [-I, Z], [I, Z], [-ILc, Z], [ILc, Z],
                         [-G, -np.eye(p)], [G, -np.eye(p)], [np.zeros((p, m)), -np.eye(p)]])
        Mk = np.concatenate([
            -ub[0] + Im[:, 0] * ul + ILc @ dprev, ub[1] - Im[:, 0] * ul - ILc @ dprev,
            -dub[0] + dprev, dub[1] - dprev,
            -Dub[0] + Im[:, 0] * dup, Dub[1] - Im[:, 0] * dup,
            -yb[0] + ypr + F @ dx, yb[1] - ypr - F @ dx, np.zeros(p)])
        x = osqp_solve(Hq, q, Ecal, -np.inf * np.ones_like(Mk), Mk)[0]
        du_ref = dup + x[0]  # Δu(t) = Δu(t−1) + Δδu(t)
        np.testing.assert_allclose(float(u[0]), up[t] + du_ref, rtol=0, atol=1e-5)
        slack_ref = np.max(x[m:])
        np.testing.assert_allclose(float(info.slack), slack_ref, rtol=0, atol=1e-5)
        n_active += slack_ref > 1e-6
    assert n_active >= 1  # the output bound is actually violated somewhere


def estar(A, B, C, Ap, Bp, Cp, N, Q, R, r):
    """(3.26) with t = 0, m = p = N (numpy)."""
    Aa, Ba, Ca = augment(A, B, C)
    G, _ = loops_GF(Aa, Ba, Ca, N, N)
    Apa, Bpa, Cpa = augment(Ap, Bp, Cp)
    Gp, _ = loops_GF(Apa, Bpa, Cpa, N, N)
    IL = np.eye(N) - np.eye(N, k=-1)
    Hc = IL.T @ G.T @ (Q * np.eye(N)) @ G @ IL + IL.T @ (R * np.eye(N)) @ IL
    H1 = np.eye(N) - np.linalg.solve(Hc, IL.T @ (R * np.eye(N)) @ IL)
    H2 = np.linalg.solve(Hc, IL.T @ G.T * Q)
    uinf = np.linalg.solve(np.eye(N) - H1 + H2 @ Gp @ IL, H2 @ r)
    return r - Gp @ IL @ uinf


def test_warm_start_duals_are_the_previous_steps_and_the_previous_batchs_first(monkeypatch):
    """The dual warm start of step t is the previous step's multipliers shifted one time
    (ILMPCRunner._shift), and at t = 0 the previous batch's t = 0 multipliers; the batch
    keeps only those two rows (qy (2, n_rows)) and the memory the t = 0 row (n_rows,), not
    an (N, n_rows) history. Checked against the multipliers each solve returned, recorded
    in a Python loop over two batches."""
    from jilmpc.controllers.ilmpc import ILMPCRunner
    rng = np.random.default_rng(5)
    N, nu, ny = 8, 1, 1
    A, B, C = random_model(rng, 2, nu, ny)
    ctrl = ILMPC(StateSpace(A, B, C), reference=0.8 * np.ones((N, 1)), p=4, m=2, W=0.01,
                 u_bounds=(-0.3, 0.3), y_bounds=(-0.2, 0.5), K=kalman(A, B, C))
    runner = ctrl.prepare()
    seen = []
    solve = ILMPCRunner._solve

    def spy(self, t, prep, f, lo, hi, x0, y0):
        out = solve(self, t, prep, f, lo, hi, x0, y0)
        seen.append((int(t), np.asarray(y0), np.asarray(out[1])))
        return out

    monkeypatch.setattr(ILMPCRunner, "_solve", spy)
    mem = runner.init(jnp.asarray(0.1 * rng.standard_normal((N + 1, ny))), jnp.zeros((N + 1, 0)))
    assert mem.qy.shape == (ctrl.n_rows,)
    firsts = [np.zeros(ctrl.n_rows)]
    for _ in range(2):
        bs = runner.begin(mem)
        assert bs.qy.shape == (2, ctrl.n_rows)
        start = len(seen)
        for t in range(N):
            bs, _, _ = runner.step(mem, bs, jnp.int32(t), jnp.asarray(rng.standard_normal(ny)),
                                   jnp.zeros(0))
        mem = runner.end(mem, bs, jnp.asarray(rng.standard_normal(ny)), jnp.zeros(0))
        batch = seen[start:]
        assert [t for t, _, _ in batch] == list(range(N))
        np.testing.assert_array_equal(batch[0][1], firsts[-1])
        for (_, _, y_prev), (_, y0, _) in zip(batch, batch[1:], strict=False):
            shifted = runner._shift(jnp.asarray(y_prev), rows=True)
            np.testing.assert_array_equal(y0, np.asarray(shifted))
        firsts.append(batch[0][2])
        np.testing.assert_array_equal(np.asarray(mem.qy), batch[0][2])
    assert np.any(firsts[1] != 0)   # the first step's bounds are active, so the check has teeth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_converged_error_equals_estar(seed):
    """(d): e_k → e* of (3.26) (1e-8) and → 0 for R = 0 (Theorem 3.2), with mismatch."""
    rng = np.random.default_rng(100 + seed)
    N = 8
    A, B, C = random_model(rng, 2, 1, 1)
    Ap = A + 0.03 * rng.standard_normal(A.shape)
    Bp = B * (1 + 0.15 * rng.standard_normal(B.shape))
    Cp = C * (1 + 0.1 * rng.standard_normal(C.shape))
    r = np.sin(np.linspace(0.3, 2.5, N))[:, None]
    plant = LinearTestPlant(Ap, Bp, Cp, N)
    for R in (0.05, 0.0):
        ctrl = ILMPC(StateSpace(A, B, C), reference=r, p=N, m=N, Q=1.0, R=R, P=0.02,
                     K=kalman(A, B, C))
        rec = simulate(plant, ctrl, 150, jax.random.key(0))
        e_last = np.asarray(rec.e[-1, :, 0])
        e_ref = estar(A, B, C, Ap, Bp, Cp, N, 1.0, R, r[:, 0])
        np.testing.assert_allclose(e_last, e_ref, rtol=0, atol=1e-8)
        if R == 0.0:
            assert np.max(np.abs(e_last)) < 1e-8
        else:
            assert np.max(np.abs(e_ref)) > 1e-3  # the converged error is genuinely nonzero


def test_validation_errors():
    A, B, C = np.array([[0.9]]), np.array([[1.0]]), np.array([[1.0]])
    m = StateSpace(A, B, C)
    K = kalman(A, B, C)
    r = np.ones((10, 1))
    with pytest.raises(ValueError, match="exactly one of reference"):
        ILMPC(m, p=5, K=K)
    with pytest.raises(ValueError, match="p=20 exceeds N"):
        ILMPC(m, reference=r, p=20, W=0.1, K=K)
    with pytest.raises(ValueError, match="m=6 exceeds p"):
        ILMPC(m, reference=r, p=5, m=6, W=0.1, K=K)
    with pytest.raises(ValueError, match="noise=jl.Noise"):
        ILMPC(m, reference=r, p=5, W=0.1)
    with pytest.raises(ValueError, match="symmetric"):
        ILMPC(StateSpace(np.eye(2) * 0.5, np.eye(2), np.eye(2)), reference=np.ones((10, 2)), p=5,
              Q=np.array([[1.0, 0.5], [0.0, 1.0]]), W=0.1, K=kalman(np.eye(2) * 0.5, np.eye(2), np.eye(2)))
    with pytest.raises(ValueError, match="lo > hi"):
        ILMPC(m, reference=r, p=5, W=0.1, K=K, u_bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="outside 1..N"):
        ILMPC(m, points=[[(0, 1.0)]], N=10, p=5, W=0.1, K=K)
    with pytest.raises(ValueError, match="needs N"):
        ILMPC(m, points=[[(3, 1.0)]], p=5, W=0.1, K=K)
    with pytest.raises(ValueError, match="does not stabilise"):
        ILMPC(m, reference=r, p=5, W=0.1, K=np.zeros((2, 1)))
    with pytest.raises(ValueError, match="not observable"):
        ILMPC(StateSpace(np.eye(2) * 0.5, np.eye(2), np.ones((1, 2))), reference=r, p=5, W=0.1,
              K=np.zeros((4, 1)))
    with pytest.raises(ValueError, match="Theorem 4.1"):
        ILMPC(m, reference=r, p=5, W=0.1, K=K, observer=jl.LearningObserver(L=np.array([[3.0], [0.0]])))
    # the ILO gain lives in the observer object: no L keyword valid for one observer only
    with pytest.raises(TypeError, match="'L'"):
        ILMPC(m, reference=r, p=5, W=0.1, K=K, L=np.array([[1.0], [0.0]]))
    with pytest.raises(ValueError, match="jl.KalmanObserver"):
        ILMPC(m, reference=r, p=5, W=0.1, K=K, observer="luenberger")
    with pytest.raises(ValueError, match="singular"):
        ILMPC(m, points=[[(10, 1.0)]], N=10, p=3, K=K)


def test_noise_designs_kalman_gain():
    """noise=jl.Noise(Qx, Qu, Rn) gives the gain (2.63) of the augmented model (2.58) with
    W = blkdiag(Qx, Qu), by scipy's DARE (rtol 1e-10: two Riccati solvers)."""
    A, B, C = np.array([[0.9, 0.1], [0.0, 0.7]]), np.array([[0.5], [1.0]]), np.array([[1.0, 0.4]])
    noise = jl.estimation.Noise(Qx=np.array([0.1, 0.05]), Qu=1e-4, Rn=1e-4)
    ctrl = ILMPC(StateSpace(A, B, C), reference=np.ones((10, 1)), p=5, W=0.1, noise=noise)
    K = kalman(A, B, C, q=np.diag([0.1, 0.05, 1e-4]), rn=1e-4)
    np.testing.assert_allclose(np.asarray(ctrl.K), K, rtol=1e-10)


def test_grad_through_design_wrt_weights():
    """Gradients of the simulated error w.r.t. W flow through the JAX design (vs FD)."""
    rng = np.random.default_rng(5)
    N = 10
    A, B, C = random_model(rng, 2, 1, 1)
    plant = LinearTestPlant(A * 1.05, B * 1.2, C, N)
    ctrl = ILMPC(StateSpace(A, B, C), reference=np.ones((N, 1)), p=6, m=3, W=0.1, K=kalman(A, B, C))

    def loss(w):
        c = eqx.tree_at(lambda c: c.W, ctrl, w * jnp.eye(1))
        return jnp.sum(simulate(plant, c, 2, jax.random.key(0)).error_norm ** 2)

    g = jax.grad(loss)(0.1)
    h = 1e-6
    fd = (loss(0.1 + h) - loss(0.1 - h)) / (2 * h)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


def test_box_path_equals_osqp():
    """u and Δu bounds alone take jl.qp's box path (intersected boxes); = OSQP on the
    explicit problem (both boxes as rows)."""
    rng = np.random.default_rng(2)
    N, p0, m0 = 10, 6, 3
    A, B, C = random_model(rng, 2, 1, 1)
    Wc = 0.05
    ub, Dub = (-0.3, 0.3), (-0.2, 0.25)
    r = np.ones((N, 1))
    ctrl = ILMPC(StateSpace(A, B, C), reference=r, p=p0, m=m0, W=Wc, K=kalman(A, B, C),
                 u_bounds=ub, Du_bounds=Dub)
    assert ctrl.box
    runner = ctrl.prepare()
    Aa, Ba, Ca = augment(A, B, C)
    for t in (0, 5, 9):
        mem, bs, y = random_state(ctrl, t, rng, su=0.2)
        u = jstep(runner, mem, bs, jnp.int32(t), jnp.asarray(y))[1]
        p, m = min(p0, N - t), min(m0, N - t)
        G, F = loops_GF(Aa, Ba, Ca, p, m)
        IL = np.eye(m) - np.eye(m, k=-1)
        Ia = np.eye(m, 1)
        GL = G @ IL
        dx = filt(ctrl, mem, bs, t, y)
        dup = np.asarray(bs.du1)
        e_p = (r - np.asarray(mem.y)[1:])[t:t + p, 0]
        H = GL.T @ GL + Wc * IL.T @ IL
        f = -GL.T @ (e_p - F @ dx + G @ Ia @ dup) - Wc * IL.T @ Ia @ dup
        um = np.asarray(mem.u)[t:t + m, 0]
        Acon = np.vstack([np.eye(m), np.eye(m)])
        lo = np.concatenate([ub[0] - um, np.full(m, Dub[0])])
        hi = np.concatenate([ub[1] - um, np.full(m, Dub[1])])
        x = osqp_solve(H, f, Acon, lo, hi)[0]
        np.testing.assert_allclose(float(u[0]), um[0] + x[0], atol=1e-6)
        assert ub[0] - 1e-9 <= float(u[0]) <= ub[1] + 1e-9
