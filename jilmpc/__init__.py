"""jilmpc: iterative learning model predictive control in JAX.

Public API, re-exported from the modules; nothing else lives here. Control
numerics are float64: call ``jax.config.update("jax_enable_x64", True)`` first.
"""

__version__ = "0.1.0"

# --- systems, lifted (Ch. 1-2 foundations) ---
# --- qp ---
# --- estimation ---
# --- ilc ---
# --- plants ---
# --- ilmpc, simulate ---
# --- bvrt ---
# --- analysis ---
from . import analysis  # noqa: E402,F401

# --- sweep, tune ---
from .sweep import SweepStats, grid, plot_sweep, sweep, sweep_stats  # noqa: E402,F401
# --- plotting ---
from . import plotting  # noqa: E402,F401
