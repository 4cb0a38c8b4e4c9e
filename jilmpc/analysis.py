"""Convergence analysis: batch-to-batch error maps, Φ (2.55), converged errors e*
(1.17, 3.26, 4.68), noise floor (5.60) and error-norm metrics.

Sections are kept in chapter order; each function gives its equation number.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# --- Chapter 1: lifted ILC error maps ---------------------------------------

# --- Chapters 2 and 3: ILMPC convergence matrix and converged error ---------

# --- Chapter 4: point-to-point converged error ------------------------------

# --- Chapter 5: noise floor -------------------------------------------------
