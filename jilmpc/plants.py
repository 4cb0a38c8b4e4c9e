"""Plants for closed-loop simulation: the plant protocol, linear plants with
disturbances and noise, and ODE plants integrated with diffrax.

Protocol (every plant is an ``eqx.Module``; all methods jit/vmap-able):
  plant.N, plant.n_u, plant.n_y, plant.n_d, plant.dt      static sizes
  plant.reset(key, k) -> state          batch k (1-based, may be traced) at t = 0;
                                        draws that batch's noise/disturbances
  plant.output(state, t) -> (y_meas, y_true)   (n_y,) each, t in 0..N
  plant.measured_disturbance(state, t) -> (n_d,)
  plant.step(state, u, t) -> state      advance t -> t+1, u (n_u,) held (ZOH)
"""

from __future__ import annotations

# --- linear plants, disturbances, noise --------------------------------------

# --- batch reactor (2.72)-(2.73) and step-test identification ----------------

# --- semi-batch reactor (4.78) ----------------------------------------------
