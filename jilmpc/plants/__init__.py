"""Plants: the protocol (:class:`AbstractPlant`), exogenous signals, linear, ODE and map
plants, the thesis's reactors, and models from a plant (linearisation, step test)."""

from .base import AbstractPlant, ExogenousPlant, open_loop
from .exogenous import Disturbance, Exogenous, PlantState, from_batch
from .linear import LinearPlant
from .models import linear_model, step_test
from .ode import MapPlant, ODEPlant
from .reactors import (
    BatchReactor,
    FeedGate,
    SemiBatchReactor,
    batch_reactor_field,
    semi_batch_field,
)
from .stochastic import StochasticPlant, StochasticPlantState, stochastic_plant
