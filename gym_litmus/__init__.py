"""gym_litmus: should you train an RL agent for this system, or will model-based control do?

A litmus test after Schulte, Eichelbeck and Althoff, "To Learn or Not to Learn":
:func:`check` runs it on a gymnasium env and an approximate model and returns a
:class:`LitmusReport` with the knowledge advantage kappa, the learnability rho and a
verdict. Importing the package registers the benchmark envs (``gym_litmus/...``).
It does not import torch or stable-baselines3.
"""

from __future__ import annotations

import gym_litmus_envs  # noqa: F401  (registers the benchmark envs)
from gym_litmus import plots  # noqa: F401  (the old path of gym_litmus.report.figures; no matplotlib until drawn)
from gym_litmus.control.closed_loop import ScenarioResult, run_scenarios
from gym_litmus.control.mpc import MPC, SolverStats
from gym_litmus.data.reset import InitialStateSetter, ResetFn
from gym_litmus.data.trajectory import Trajectory, Transitions
from gym_litmus.data.wrapper import LitmusWrapper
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
)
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
    "SolverStats",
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
