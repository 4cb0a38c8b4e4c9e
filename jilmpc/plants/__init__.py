"""Plants: the protocol (:class:`AbstractPlant`), exogenous signals, linear and ODE plants."""

from ._all import (
    ARXModel,
    BatchReactor,
    BatchReactorState,
    Disturbance,
    Exogenous,
    LinearPlant,
    LinearPlantState,
    SemiBatchReactor,
    SemiBatchState,
    arx_second_order,
    from_batch,
    identify_second_order,
    reactor_model_thesis,
)
from .base import AbstractPlant, open_loop
from .stochastic import StochasticPlant, StochasticPlantState, stochastic_plant
