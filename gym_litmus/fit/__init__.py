"""Models fitted to recorded data: the learnt residual correction, calibration, system identification."""

from gym_litmus.fit.calibration import Calibration, CalibrationSummary, calibrate
from gym_litmus.fit.correction import CorrectedModel, ResidualFit, fit_residual_model
from gym_litmus.fit.sysid import IdentifiedModel, ModelFit, fit_model

__all__ = [
    "Calibration",
    "CalibrationSummary",
    "CorrectedModel",
    "IdentifiedModel",
    "ModelFit",
    "ResidualFit",
    "calibrate",
    "fit_model",
    "fit_residual_model",
]
