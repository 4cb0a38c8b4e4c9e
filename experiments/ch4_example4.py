"""Chapter 4, Example 4 (§4.4.4): PTP ILMPC of the nonlinear semi-batch reactor (4.78).

The plant is :class:`jilmpc.plants.SemiBatchReactor` (diffrax); the controller model
is either the thesis's printed linear model (4.79) or our own linearisation of
(4.78) (``model="linearised"``): jax.jacfwd at x_s = [298.15, 1, 0, 1, 100],
u_s = [0, 298.15], ZOH at 1 min, minimal realisation, incremental augmentation.
"""

from __future__ import annotations

import numpy as np

from jilmpc.systems import (
    StateSpace,
    c2d,
    incremental,
    linearize,
    markov_parameters,
    minimal_realization,
)

X_S = (298.15, 1.0, 0.0, 1.0, 100.0)
U_S = (0.0, 298.15)

# (4.79), incremental form x = [x̄; u(t−1)], input δu.
_A79 = np.array([
    [2.367, -1.300, -0.002, 0.088, 0.025],
    [1.631, -0.548, -0.003, 0.076, 0.027],
    [0.003, -0.003, 1.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 1.0],
])
_B79 = np.array([[0.088, 0.025], [0.076, 0.027], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
_C79 = np.array([[0.680, 0.734, 0.001, 0.0, 0.0], [-49.855, 46.189, 0.911, 0.0, 0.0]])


def thesis_model(*, augmented: bool = False) -> StateSpace:
    """The thesis's linear model (4.79).

    ``augmented=True``: the printed 5-state incremental model (input δu).
    ``augmented=False``: its core (Ā, B̄, C̄) with input u (3 states), from which
    :func:`jilmpc.systems.incremental` gives (4.79) back exactly.
    """
    if augmented:
        return StateSpace(_A79, _B79, _C79, dt=1.0)
    return StateSpace(_A79[:3, :3], _A79[:3, 3:], _C79[:, :3], dt=1.0)


def continuous_linearisation(plant=None, x_s=X_S, u_s=U_S):
    """(A_c, B_c, C_c) of (4.78) at (x_s, u_s) by jax.jacfwd (feed gate not applied)."""
    import jax
    import jax.numpy as jnp

    from jilmpc.plants import SemiBatchReactor

    plant = SemiBatchReactor() if plant is None else plant
    x_s, u_s = jnp.asarray(x_s, dtype=float), jnp.asarray(u_s, dtype=float)
    A_c, B_c = linearize(plant.rhs, x_s, u_s)
    C_c = jax.jacfwd(plant.output_map)(x_s)
    return A_c, B_c, C_c


def linearised_model(plant=None, *, augmented: bool = True, dt: float = 1.0) -> StateSpace:
    """Our linear model of (4.78): jacfwd → ZOH → minimal realisation (→ incremental).

    Returns the 5-state incremental model if ``augmented`` (compare (4.79)), else the
    3-state minimal model with input u.
    """
    A_c, B_c, C_c = continuous_linearisation(plant)
    core = minimal_realization(c2d(A_c, B_c, C_c, dt=dt))
    return incremental(core) if augmented else core


def compare_models(lin: StateSpace, thesis: StateSpace, n: int = 10) -> dict:
    """Eigenvalues and Markov parameters of two incremental models of the reactor.

    The Markov parameters C Aⁱ B of an incremental model are the step-response
    coefficients of the core model; both are printed, with the minimal order of ours.
    """
    A_c, B_c, C_c = continuous_linearisation()
    core = minimal_realization(c2d(A_c, B_c, C_c, dt=1.0))
    M_lin = np.asarray(markov_parameters(lin, n))
    M_th = np.asarray(markov_parameters(thesis, n))
    core_th = thesis_model()
    return {
        "continuous": (np.asarray(A_c), np.asarray(B_c), np.asarray(C_c)),
        "minimal_order": core.n_x,
        "eig_linearised": sorted(np.linalg.eigvals(np.asarray(core.A)).real.tolist()),
        "eig_thesis": sorted(np.linalg.eigvals(np.asarray(core_th.A)).real.tolist()),
        "markov_linearised": M_lin.tolist(),
        "markov_thesis": M_th.tolist(),
        "markov_rel_diff": (np.abs(M_lin - M_th) / np.maximum(np.abs(M_th), 1e-3)).max(axis=0).tolist(),
    }
