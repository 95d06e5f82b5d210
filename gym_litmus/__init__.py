"""gym_litmus: should you train an RL agent for this system, or will model-based control do?

A litmus test after Schulte, Eichelbeck and Althoff, "To Learn or Not to Learn":
:func:`check` runs it on a gymnasium env and an approximate model and returns a
:class:`LitmusReport` with the knowledge advantage kappa, the learnability rho and a
verdict. Importing the package registers the benchmark envs (``gym_litmus/...``).
It does not import torch or stable-baselines3.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

import gym_litmus_envs  # noqa: F401  (registers the benchmark envs)
from gym_litmus.errors import (
    CheckpointError,
    CompilationError,
    ConformanceError,
    DimensionMismatchError,
    EnvStepError,
    IdentificationError,
    InvalidArgumentError,
    InvalidModelError,
    InvalidTypeError,
    LitmusError,
    LitmusWarning,
    MissingDependencyError,
    NegativeCostError,
    NoDataError,
    NonFiniteDataError,
    NonFiniteModelError,
    RecordingError,
    ReportFormatError,
    SolverError,
    Terminated,
    TrainingAborted,
    UnsupportedActionSpaceError,
)

if TYPE_CHECKING:  # the names below are imported on first use (PEP 562), so `import gym_litmus` stays light
    from gym_litmus import plots  # noqa: F401
    from gym_litmus.control.closed_loop import ScenarioResult, run_scenarios
    from gym_litmus.control.mpc import MPC, SolverStats
    from gym_litmus.control.policy import MPCPolicy
    from gym_litmus.data.reset import InitialStateSetter, ResetFn
    from gym_litmus.data.trajectory import Trajectory, Transitions
    from gym_litmus.data.wrapper import LitmusWrapper
    from gym_litmus.fit.calibration import Calibration, calibrate
    from gym_litmus.fit.sysid import IdentifiedModel, ModelFit, fit_model
    from gym_litmus.measure.identify import BoxConcentration, Identification, identify_disturbance_set
    from gym_litmus.measure.knowledge import KnowledgeAdvantage, knowledge_advantage
    from gym_litmus.measure.learnability import Learnability, learnability
    from gym_litmus.measure.preflight import ModelCheck, check_model
    from gym_litmus.measure.rdc import rdc, rdc_permutation_null
    from gym_litmus.measure.sanity import Sanity
    from gym_litmus.model.approx import (
        ApproxModel,
        ControlTask,
        Model,
        ModelFunctions,
        ODEModel,
        ProcessNoiseModel,
        QuadraticCost,
        discretize,
        lqr_terminal_cost,
    )
    from gym_litmus.model.disturbance import DisturbanceSet
    from gym_litmus.model.params import with_params
    from gym_litmus.pipeline.check import check
    from gym_litmus.pipeline.options import CheckOptions, ExecutionOptions
    from gym_litmus.report.findings import VERDICTS
    from gym_litmus.report.handover import CorrectedApproxModel, load_corrected
    from gym_litmus.report.litmus_report import LitmusReport
    from gym_litmus.validate import ValidationResult, validate

__version__ = "0.1.0"

__all__ = [
    "check",
    "CheckOptions",
    "ExecutionOptions",
    "check_model",
    "ModelCheck",
    "calibrate",
    "Calibration",
    "with_params",
    "fit_model",
    "IdentifiedModel",
    "ModelFit",
    "Sanity",
    "InitialStateSetter",
    "ResetFn",
    "BoxConcentration",
    "LitmusWarning",
    "validate",
    "ValidationResult",
    "LitmusWrapper",
    "LitmusReport",
    "VERDICTS",
    "ApproxModel",
    "Model",
    "ODEModel",
    "ProcessNoiseModel",
    "ControlTask",
    "QuadraticCost",
    "ModelFunctions",
    "discretize",
    "lqr_terminal_cost",
    "MPC",
    "MPCPolicy",
    "SolverStats",
    "CorrectedApproxModel",
    "load_corrected",
    "DisturbanceSet",
    "Identification",
    "identify_disturbance_set",
    "KnowledgeAdvantage",
    "knowledge_advantage",
    "ScenarioResult",
    "run_scenarios",
    "Learnability",
    "learnability",
    "rdc",
    "rdc_permutation_null",
    "Trajectory",
    "Transitions",
    "LitmusError",
    "InvalidArgumentError",
    "InvalidModelError",
    "DimensionMismatchError",
    "UnsupportedActionSpaceError",
    "NonFiniteDataError",
    "NegativeCostError",
    "NoDataError",
    "ConformanceError",
    "CompilationError",
    "IdentificationError",
    "TrainingAborted",
    "MissingDependencyError",
    "CheckpointError",
    "EnvStepError",
    "InvalidTypeError",
    "NonFiniteModelError",
    "RecordingError",
    "ReportFormatError",
    "SolverError",
    "Terminated",
]

#: Public name -> the module it comes from, imported when the name is first used.
_LAZY: dict[str, str] = {
    "ScenarioResult": "gym_litmus.control.closed_loop",
    "run_scenarios": "gym_litmus.control.closed_loop",
    "MPC": "gym_litmus.control.mpc",
    "SolverStats": "gym_litmus.control.mpc",
    "MPCPolicy": "gym_litmus.control.policy",
    "InitialStateSetter": "gym_litmus.data.reset",
    "ResetFn": "gym_litmus.data.reset",
    "Trajectory": "gym_litmus.data.trajectory",
    "Transitions": "gym_litmus.data.trajectory",
    "LitmusWrapper": "gym_litmus.data.wrapper",
    "Calibration": "gym_litmus.fit.calibration",
    "calibrate": "gym_litmus.fit.calibration",
    "IdentifiedModel": "gym_litmus.fit.sysid",
    "ModelFit": "gym_litmus.fit.sysid",
    "fit_model": "gym_litmus.fit.sysid",
    "BoxConcentration": "gym_litmus.measure.identify",
    "Identification": "gym_litmus.measure.identify",
    "identify_disturbance_set": "gym_litmus.measure.identify",
    "KnowledgeAdvantage": "gym_litmus.measure.knowledge",
    "knowledge_advantage": "gym_litmus.measure.knowledge",
    "Learnability": "gym_litmus.measure.learnability",
    "learnability": "gym_litmus.measure.learnability",
    "ModelCheck": "gym_litmus.measure.preflight",
    "check_model": "gym_litmus.measure.preflight",
    "rdc": "gym_litmus.measure.rdc",
    "rdc_permutation_null": "gym_litmus.measure.rdc",
    "Sanity": "gym_litmus.measure.sanity",
    "ApproxModel": "gym_litmus.model.approx",
    "ControlTask": "gym_litmus.model.approx",
    "Model": "gym_litmus.model.approx",
    "ModelFunctions": "gym_litmus.model.approx",
    "ODEModel": "gym_litmus.model.approx",
    "ProcessNoiseModel": "gym_litmus.model.approx",
    "QuadraticCost": "gym_litmus.model.approx",
    "discretize": "gym_litmus.model.approx",
    "lqr_terminal_cost": "gym_litmus.model.approx",
    "DisturbanceSet": "gym_litmus.model.disturbance",
    "with_params": "gym_litmus.model.params",
    "check": "gym_litmus.pipeline.check",
    "CheckOptions": "gym_litmus.pipeline.options",
    "ExecutionOptions": "gym_litmus.pipeline.options",
    "VERDICTS": "gym_litmus.report.findings",
    "LitmusReport": "gym_litmus.report.litmus_report",
    "CorrectedApproxModel": "gym_litmus.report.handover",
    "load_corrected": "gym_litmus.report.handover",
    "ValidationResult": "gym_litmus.validate",
    "validate": "gym_litmus.validate",
}


def __getattr__(name: str) -> Any:
    """The public names, imported on first use: ``import gym_litmus`` loads no solver, pandas or scipy."""
    if name == "plots":
        return importlib.import_module("gym_litmus.plots")
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gym_litmus' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | {"plots"})


class _Package(types.ModuleType):
    """``gym_litmus`` itself: ``gym_litmus.validate`` stays the function when its module is imported.

    Importing a submodule binds it as an attribute of its package, and the module
    ``gym_litmus.validate`` has the name of the function ``gym_litmus.validate``; imported
    eagerly, the package used to bind the function after it. Lazily, this keeps the function.
    """

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, types.ModuleType) and name in _LAZY and _LAZY[name] == f"{__name__}.{name}":
            if name in globals():  # the function is already here
                return
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
