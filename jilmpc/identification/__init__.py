"""Identification from data: step tests (second-order ARX, (2.74)), iterative learning
identification of Markov parameters and OKID/ERA (Chapter 5)."""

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
from .step_test import ARXModel, arx_second_order, identify_second_order
