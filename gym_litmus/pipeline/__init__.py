"""The litmus test as one call: :func:`check` runs the stages (record, identify, kappa, rho, realisable, report)."""

from gym_litmus.pipeline.check import check
from gym_litmus.pipeline.options import CheckOptions, ExecutionOptions

__all__ = ["CheckOptions", "ExecutionOptions", "check"]
