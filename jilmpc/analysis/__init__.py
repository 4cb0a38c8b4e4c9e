"""Convergence analysis: batch-to-batch error maps, Φ (2.55), converged errors e*
(1.17, 3.26, 4.68), noise floor (5.60) and error-norm metrics.

* :mod:`.norms` — :func:`spectral_radius`, :func:`induced_norm`, :func:`induced_norms`,
  :func:`batch_map_norms`.
* :mod:`.ilc` — Chapter 1: :func:`ilc_input_map`, :func:`ilc_error_map`,
  :func:`ilc_converged_input`, :func:`ilc_converged_error` (1.16)/(1.17),
  :func:`hoilc_companion` (1.18).
* :mod:`.ilmpc` — Chapters 2–4: :func:`ilmpc_batch_map` Φ (2.55),
  :func:`ilmpc_converged_error` (3.26), :func:`converged_error_scalar` (3.29),
  :func:`ptp_converged_error` / :func:`ptp_converged_error_lifted` (4.68).
* :mod:`.stochastic` — Chapter 5: :func:`output_covariance`, :func:`noise_floor` (5.60).
"""

from .ilc import (
    hoilc_companion,
    ilc_converged_error,
    ilc_converged_input,
    ilc_error_map,
    ilc_input_map,
)
from .ilmpc import (
    converged_error_scalar,
    ilmpc_batch_map,
    ilmpc_converged_error,
    ptp_converged_error,
    ptp_converged_error_lifted,
)
from .norms import batch_map_norms, induced_norm, induced_norms, spectral_radius
from .stochastic import noise_floor, output_covariance

__all__ = [
    "spectral_radius",
    "induced_norm",
    "induced_norms",
    "batch_map_norms",
    "ilc_input_map",
    "ilc_error_map",
    "ilc_converged_input",
    "ilc_converged_error",
    "hoilc_companion",
    "ilmpc_batch_map",
    "ilmpc_converged_error",
    "converged_error_scalar",
    "ptp_converged_error_lifted",
    "ptp_converged_error",
    "output_covariance",
    "noise_floor",
]
