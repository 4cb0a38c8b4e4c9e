"""jilmpc: iterative learning model predictive control in JAX.

Public API, re-exported from the modules; nothing else lives here. Control
numerics are float64: call ``jax.config.update("jax_enable_x64", True)`` first.
"""

__version__ = "0.1.0"

# --- systems, lifted (Ch. 1-2 foundations) ---
from . import systems  # noqa: E402,F401,I001
from .lifted import (  # noqa: E402,F401
    cumulative_matrix,
    difference_matrix,
    disturbance_matrix,
    extraction_matrix,
    extraction_vector,
    first_block,
    horizon_matrices,
    lifted,
    stacked_identity,
)
from .systems import (  # noqa: E402,F401
    StateSpace,
    c2d,
    incremental,
    incremental_observable,
    is_controllable,
    is_observable,
    linearize,
    markov_parameters,
    minimal_realization,
    polymul,
    tf2ss,
    velocity,
    velocity_observable,
)

# --- qp ---
from . import qp  # noqa: E402,F401
# --- estimation ---
from . import estimation  # noqa: E402,F401
from .estimation import (  # noqa: E402,F401
    ILO, KalmanFilter, Noise, dare, incremental_kalman_gain, kalman_gain,
)
# --- ilc ---
from .ilc import (  # noqa: E402,F401
    ILCLaw,
    ILCState,
    LiftedRecord,
    amann_law,
    arimoto_law,
    general_law,
    higher_order_law,
    lee_law,
    pid_law,
    pid_matrix,
    run_lifted,
    tao_law,
    tao_matrices,
    togai_yamano_law,
)
from .ilc import PTPILC, PTPILCState, ptp_ilc, simulate_ilc  # noqa: E402,F401
# --- plants ---
from .plants import Disturbance, LinearPlant, LinearPlantState, from_batch  # noqa: E402,F401
from .plants import (  # noqa: E402,F401
    ARXModel, BatchReactor, BatchReactorState, arx_second_order, identify_second_order,
    reactor_model_thesis,
)
from .plants import SemiBatchReactor  # noqa: E402,F401
# --- ilmpc, simulate ---
from .ilmpc import ILMPC, ILMPCRunner, StepInfo, reference_from_points  # noqa: E402,F401
from .simulate import Record, run_batch, simulate  # noqa: E402,F401
# --- bvrt ---
from . import bvrt  # noqa: E402,F401
from .bvrt import (  # noqa: E402,F401
    BVRTPlant, era, filtered_output, ili_update, okid_kalman_gain, okid_update, simulate_bvrt,
)
# --- analysis ---
from . import analysis  # noqa: E402,F401

# --- sweep, tune ---
from .sweep import SweepStats, grid, plot_sweep, sweep, sweep_stats  # noqa: E402,F401
from .tune import (  # noqa: E402,F401
    CHOLESKY,
    LOG,
    SOFTPLUS,
    TuneResult,
    closed_loop_loss,
    tracking_loss,
    tune,
    with_weights,
)
# --- plotting ---
from . import plotting  # noqa: E402,F401
