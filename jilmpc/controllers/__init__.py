"""Controllers: the protocol (:class:`AbstractController`), ILMPC, the Chapter 1 laws and
the open-loop PTP ILC."""

from .base import AbstractController, AbstractRunner, StepInfo, no_info
from .ilc import (
    PTPILC,
    ILCLaw,
    ILCRecord,
    ILCState,
    LiftedRecord,
    PTPILCState,
    amann_law,
    arimoto_law,
    general_law,
    higher_order_law,
    lee_law,
    pid_law,
    pid_matrix,
    ptp_ilc,
    run_lifted,
    run_open_loop,
    simulate_ilc,
    tao_law,
    tao_matrices,
    togai_yamano_law,
)
from .ilmpc import ILMPC, ILMPCBatch, ILMPCMemory, ILMPCRunner, reference_from_points
