"""The approximate model and what the test asks of it: f(x, u, w), the control task, W and its draws.

:mod:`~gym_litmus.model.approx` holds the :class:`ApproxModel` protocol, the ``Model``
base classes, the :class:`ControlTask` and the traced :class:`ModelFunctions`;
:mod:`~gym_litmus.model.disturbance` the disturbance box W and
:mod:`~gym_litmus.model.sampling` how closed loops draw from it;
:mod:`~gym_litmus.model.params` a model's physical parameters;
:mod:`~gym_litmus.model.names` what to call states and inputs. The benchmark envs
(``gym_litmus_envs``) import this wing only.
"""

from gym_litmus.model.approx import (
    ApproxModel,
    ControlTask,
    DiscreteUpdate,
    Model,
    ModelFunctions,
    ODEModel,
    ProcessNoiseModel,
    QuadraticCost,
    discretize,
    lqr_terminal_cost,
    validate_model,
)
from gym_litmus.model.disturbance import DisturbanceSet
from gym_litmus.model.names import VariableNames, variable_names
from gym_litmus.model.params import declared_params, merge_params, with_params
from gym_litmus.model.sampling import W_SAMPLINGS, ResampledDisturbances, WSampling, disturbance_sampler

__all__ = [
    "W_SAMPLINGS",
    "ApproxModel",
    "ControlTask",
    "DiscreteUpdate",
    "DisturbanceSet",
    "Model",
    "ModelFunctions",
    "ODEModel",
    "ProcessNoiseModel",
    "QuadraticCost",
    "ResampledDisturbances",
    "VariableNames",
    "WSampling",
    "declared_params",
    "discretize",
    "disturbance_sampler",
    "lqr_terminal_cost",
    "merge_params",
    "validate_model",
    "variable_names",
    "with_params",
]
