"""jilmpc: iterative learning model predictive control in JAX.

Public API, re-exported from the modules; nothing else lives here. Control
numerics are float64: call ``jax.config.update("jax_enable_x64", True)`` first.

Importing jilmpc sets one thing: ``PJRT_NPROC`` (XLA's CPU thread-pool size) to 4 if it
is unset and the machine has fewer cores; it takes effect if jax has not yet started its CPU
backend. See :func:`widen_cpu_pool` for why (a deadlock of jaxlib 0.10's batched LAPACK
kernels).
"""

from . import analysis, controllers, estimation, identification, plants, qp, status, systems
from ._misc import Float32Warning, after, widen_cpu_pool
from .controllers import (
    ILI,
    ILMPC,
    OKID,
    PTPILC,
    RLS,
    AbstractController,
    AbstractRunner,
    BatchKalman,
    ILCController,
    ILCLaw,
    ILCState,
    ILMPCRunner,
    KalmanObserver,
    LearningObserver,
    PTPILCState,
    StepInfo,
    StochasticILC,
    amann_law,
    arimoto_law,
    filtered_output,
    general_law,
    higher_order_law,
    lee_law,
    pid_law,
    pid_matrix,
    ptp_ilc,
    tao_law,
    tao_matrices,
    togai_yamano_law,
)
from .estimation import ILO, KalmanFilter, Noise, dare, incremental_kalman_gain, kalman_gain
from .identification import (
    ARXModel,
    arx_second_order,
    era,
    identify_second_order,
    ili_update,
    okid_kalman_gain,
    okid_update,
)
from .lifted import (
    ReferencePoints,
    block_toeplitz,
    cumulative_matrix,
    difference_matrix,
    disturbance_matrix,
    extraction_matrix,
    extraction_vector,
    first_block,
    horizon_matrices,
    input_toeplitz,
    lifted,
    parse_points,
    stacked_identity,
)
from .plants import (
    AbstractPlant,
    BatchReactor,
    Disturbance,
    LinearPlant,
    MapPlant,
    ODEPlant,
    PlantState,
    SemiBatchReactor,
    StochasticPlant,
    from_batch,
    linear_model,
    open_loop,
    step_test,
    stochastic_plant,
)
from .simulate import Failure, Record, run_batch, simulate
from .sweep import SweepStats, grid, sweep, sweep_stats
from .systems import (
    StateSpace,
    c2d,
    incremental,
    incremental_observable,
    is_controllable,
    is_observable,
    linearize,
    markov,
    markov_parameters,
    minimal_realization,
    observable_form,
    polymul,
    tf2ss,
    van_loan,
    velocity,
    velocity_observable,
)
from .tune import (
    CHOLESKY,
    LOG,
    SOFTPLUS,
    TuneResult,
    closed_loop_loss,
    forward_gradient,
    tracking_loss,
    tune,
    with_weights,
)

__version__ = "0.1.0"

widen_cpu_pool()  # before the first array (see the module docstring)
