"""Identification from data: iterative learning identification of Markov parameters
(5.15)-(5.21) and iterative OKID + ERA (5.43)-(5.52)."""

from .ili import (
    ILIState,
    RLSState,
    ili_init,
    ili_markov,
    ili_update,
    rls_init,
    rls_update,
    solve_right,
)
from .okid import OKIDState, era, observer_to_system, okid_init, okid_kalman_gain, okid_update
