"""Ch. 2–3 analysis: Φ (2.55) predicts the simulated batch-to-batch error map; e* (3.26)
equals the simulated converged error; (3.29) is (3.26) at N = 1.

Tolerances: Φ is exact linear algebra on the same closed loop → 1e-9 relative to ‖e‖;
e* after enough batches with ρ well below 1 → 1e-8.
"""

import jax
import numpy as np
import pytest

import jilmpc as jl
from jilmpc import analysis

from helpers import ILMPCReference, abc, ilmpc_closed_loop, kalman, model_pair


@pytest.mark.parametrize("seed,p,m,P", [(0, 6, 3, 0.0), (2, 12, 12, 0.05)])
def test_phi_predicts_simulated_error_map(seed, p, m, P):
    N = 12
    plant_sys, model = model_pair(seed, 2, 1, 1)
    (A, B, C), (Ap, Bp, Cp) = abc(model), abc(plant_sys)
    r = np.sin(np.linspace(0.2, 3.0, N))[:, None]
    ctrl = jl.ILMPC(model, reference=r, p=p, m=m, W=0.2, P=P, K=kalman(A, B, C))
    Phi = analysis.ilmpc_batch_map(ctrl, plant_sys)
    rec = jl.simulate(jl.LinearPlant(plant_sys, N=N), ctrl, 5, jax.random.key(0))
    e = np.asarray(rec.e[:, :, 0])
    for k in range(1, 5):
        np.testing.assert_allclose(e[k], Phi @ e[k - 1], rtol=0, atol=1e-9 * np.linalg.norm(e[k - 1]))
    # Φ and jl.simulate both read ctrl's matrices: the independent explicit-loop ILMPC of
    # tests/helpers (its own augmented model, horizons and gains) in closed loop with the
    # plant gives the same batch-to-batch map
    ref = ILMPCReference(A, B, C, kalman(A, B, C), r, p=p, m=m, W=0.2, P=P)
    Y, _ = ilmpc_closed_loop(ref, Ap, Bp, Cp, 3)
    e_ref = r[:, 0] - Y[1:, 1:, 0]
    np.testing.assert_allclose(e_ref, e[:3], rtol=0, atol=1e-9)
    for k in range(1, 3):
        np.testing.assert_allclose(e_ref[k], Phi @ e_ref[k - 1], rtol=0,
                                   atol=1e-9 * np.linalg.norm(e_ref[k - 1]))
    nrm = analysis.batch_map_norms(Phi)   # the norms by numpy (1e-12: the same LAPACK)
    assert np.isclose(nrm["rho"], np.max(np.abs(np.linalg.eigvals(Phi))), rtol=1e-12, atol=0)
    assert np.isclose(nrm["2"], np.linalg.svd(Phi, compute_uv=False)[0], rtol=1e-12, atol=0)
    assert np.isclose(nrm["1"], np.abs(Phi).sum(0).max(), rtol=1e-12, atol=0)
    assert np.isclose(nrm["inf"], np.abs(Phi).sum(1).max(), rtol=1e-12, atol=0)
    assert nrm["rho"] <= nrm["2"] + 1e-12


def test_phi_rejects_non_ch2_weights():
    _, model = model_pair(0, 2, 1, 1)
    ctrl = jl.ILMPC(model, reference=np.ones((6, 1)), p=3, R=0.1, P=0.1, K=kalman(*abc(model)))
    with pytest.raises(ValueError, match="depends on u"):
        analysis.ilmpc_batch_map(ctrl, model)


@pytest.mark.parametrize("R", [0.1, 0.01, 0.0])
def test_estar_matches_simulation(R):
    N = 8
    plant_sys, model = model_pair(3, 2, 1, 1)
    A, B, C = abc(model)
    r = np.linspace(0.2, 1.0, N)[:, None]
    ctrl = jl.ILMPC(model, reference=r, p=N, m=N, R=R, P=0.01, K=kalman(A, B, C))
    rec = jl.simulate(jl.LinearPlant(plant_sys, N=N), ctrl, 120, jax.random.key(0))
    e_star = analysis.ilmpc_converged_error(ctrl, plant_sys)
    np.testing.assert_allclose(np.asarray(rec.e[-1]), e_star, rtol=0, atol=1e-8)
    if R == 0.0:
        assert np.max(np.abs(e_star)) < 1e-12
    else:
        assert np.max(np.abs(e_star)) > 1e-3


def test_scalar_estar_is_326_at_N1():
    """(3.29) equals (3.26) for N = 1, SISO (G = CB of model, G_p = CB of plant)."""
    A, B, C = np.array([[0.7]]), np.array([[0.8]]), np.array([[1.0]])
    Ap, Bp = np.array([[0.6]]), np.array([[1.1]])
    for R in (0.0, 0.05, 1.0):
        ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=np.array([[2.0]]), p=1, Q=1.5, R=R,
                        P=0.1, K=kalman(A, B, C))
        e = analysis.ilmpc_converged_error(ctrl, jl.StateSpace(Ap, Bp, C))
        np.testing.assert_allclose(e[0, 0], analysis.converged_error_scalar(0.8, 1.1, 1.5, R, 2.0),
                                   rtol=1e-12, atol=1e-14)
    # R → ∞ leaves e* → r (3.29)
    assert abs(analysis.converged_error_scalar(0.8, 1.1, 1.0, 1e12, 2.0) - 2.0) < 1e-9
