"""Thesis experiments. Every module in this package registers itself on import
(``experiments.registry.register``), so adding an experiment is adding a file."""

import importlib
import pkgutil

from .registry import REGISTRY, ThesisValue, register, run_experiment

for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    if _mod not in ("registry",) and not _mod.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod}")

__all__ = ["REGISTRY", "ThesisValue", "register", "run_experiment"]
