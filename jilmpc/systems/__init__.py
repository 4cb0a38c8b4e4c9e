"""Discrete linear state-space models and the transformations the thesis uses.

* :mod:`.statespace` — :class:`StateSpace` (a frozen, validated pytree
  ``x(t+1) = A x + B u + Bd d``, ``y = C x``, D = 0, ``dt`` static), zero-order-hold
  :func:`c2d`, the Van Loan noise discretisation :func:`van_loan`.
* :mod:`.transfer` — :func:`tf2ss` (python-control's ``num[i][j]``, ``den[i][j]``
  convention) and :func:`polymul`.
* :mod:`.forms` — :func:`incremental` (2.2), :func:`velocity` (2.14) and their
  observability tests (Proposition 2.1 / 2.2, Remark 2.1), :func:`is_controllable`,
  :func:`is_observable`, :func:`minimal_realization`, :func:`observable_form`.
* :mod:`.linearize` — :func:`linearize` (``jax.jacfwd`` of an ODE right-hand side).
* :mod:`.markov` — :func:`markov` and :func:`markov_parameters` (C Aⁱ B).
"""

from .forms import (
    incremental,
    incremental_observable,
    is_controllable,
    is_observable,
    minimal_realization,
    observable_form,
    velocity,
    velocity_observable,
)
from .impulse import markov, markov_parameters
from .linearization import linearize
from .statespace import StateSpace, c2d, van_loan
from .transfer import polymul, tf2ss
