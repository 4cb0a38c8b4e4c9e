"""Thesis experiments, installed as ``jilmpc_experiments``. Each module registers one
experiment on import (``registry.register``: a configuration, ``run(**cfg) -> results``
and ``figures(results, cfg)``); ``jilmpc list`` shows them."""

from . import (
    ch1_example_1_1,
    ch2_case1,
    ch2_case2,
    ch2_case3,
    ch3_example,
    ch4_example1,
    ch4_example2,
    ch4_example3,
    ch4_example4,
    ch5_example1,
    ch5_example2,
    tune_ch2_case1,
)
from ._report import fmt_value, thesis_rows, write_report
from .registry import (
    REGISTRY,
    ClosedLoopWarning,
    Experiment,
    ThesisValue,
    check_out_root,
    register,
    resolve,
    run_experiment,
)

__all__ = ["REGISTRY", "ClosedLoopWarning", "Experiment", "ThesisValue", "check_out_root",
           "fmt_value", "register", "resolve", "run_experiment", "thesis_rows", "write_report"]
