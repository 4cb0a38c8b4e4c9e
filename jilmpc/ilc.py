"""Classic ILC laws of Chapter 1 and the open-loop point-to-point ILC baseline
of Chapter 4, each a pure (init, update) pair over lifted vectors."""

from __future__ import annotations

# --- Chapter 1 laws ------------------------------------------------------------

# --- Chapter 4: open-loop point-to-point ILC (thesis reference [16]) -----------
