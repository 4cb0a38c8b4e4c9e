"""Controllers: the protocol (:class:`AbstractController`), ILMPC, the Chapter 1 laws and
the open-loop PTP ILC."""

from .base import AbstractController, AbstractRunner, StepInfo, no_info
from .ilmpc import (
    ILMPC,
    ILMPCBatch,
    ILMPCMemory,
    ILMPCRunner,
    KalmanObserver,
    LearningObserver,
)
from .laws import (
    ILCController,
    ILCLaw,
    ILCRunner,
    ILCState,
    amann_law,
    arimoto_law,
    general_law,
    higher_order_law,
    lee_law,
    pid_law,
    pid_matrix,
    tao_law,
    tao_matrices,
    togai_yamano_law,
)
from .ptp_ilc import PTPILC, PTPILCRunner, PTPILCState, ptp_ilc
from .stochastic_ilc import (
    ILI,
    OKID,
    RLS,
    BatchKalman,
    StochasticILC,
    StochasticILCMemory,
    StochasticILCRunner,
    convergence_residual,
    filter_matrices,
    filtered_output,
    ilc_update,
    learning_gain,
)
