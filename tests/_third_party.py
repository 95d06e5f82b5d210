"""Envs, wrappers and models as a user would write them around envs this project did not write.

Module level, so that they pickle into worker processes and gymnasium can rebuild the
wrappers from an env's spec (``module:Class`` entry points).
"""

from __future__ import annotations

import casadi as ca
import gymnasium as gym
import numpy as np

import gym_litmus
from gym_litmus import ControlTask, Model, QuadraticCost

# --- gymnasium's Pendulum-v1 ---------------------------------------------------------
PENDULUM_DT, PENDULUM_G = 0.05, 10.0


class PendulumModel(Model):
    """Pendulum-v1's own physics (theta = 0 upright), additive w on both states; no speed clip."""

    nx, nu, nw, dt = 2, 1, 2, PENDULUM_DT
    disturbance_matrix = np.eye(2)
    angle_states = (0,)  # the observation wraps theta, the model does not

    def __init__(self) -> None:
        # inputs within +-1.5 so that torque noise of +-0.3 never reaches the env's clip at 2
        self.task = ControlTask(
            u_lb=(-1.5,),
            u_ub=(1.5,),
            x0_lb=(-0.2, -0.2),
            x0_ub=(0.2, 0.2),
            stage_cost=QuadraticCost.from_arrays(np.diag([1.0, 0.1]), [[0.01]]),
            horizon=10,
            n_steps=60,
        )

    def f(self, x, u, w):
        thdot = x[1] + (3 * PENDULUM_G / 2 * ca.sin(x[0]) + 3.0 * u[0]) * self.dt
        return ca.vertcat(x[0] + thdot * self.dt, thdot) + w

    def __reduce__(self):
        return (PendulumModel, ())


def pendulum_angle(obs):
    """Pendulum-v1's observation (cos, sin, thdot) -> model state (theta, thdot)."""
    obs = np.asarray(obs, np.float64)
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


class TorqueNoise(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """I.i.d. uniform noise on the applied torque, drawn from the env's seeded generator."""

    def __init__(self, env, scale: float = 0.3):
        gym.utils.RecordConstructorArgs.__init__(self, scale=scale)
        gym.ActionWrapper.__init__(self, env)
        self.scale = scale

    def action(self, action):
        noise = self.env.unwrapped.np_random.uniform(-self.scale, self.scale, size=np.shape(action))
        return (np.asarray(action) + noise).astype(np.float32)


class AngleObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """The same pendulum observed as (theta, thdot): a second encoding of one state."""

    def __init__(self, env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def observation(self, obs):
        return pendulum_angle(np.asarray(obs, np.float64))


class PendulumOutputModel(PendulumModel):
    """The same model with the output map of Pendulum-v1's observation, for residuals='output'."""

    def g(self, x, u, w):
        return ca.vertcat(ca.cos(x[0]), ca.sin(x[0]), x[1])

    def __reduce__(self):
        return (PendulumOutputModel, ())


# --- wrappers around the project's cart pole -----------------------------------------
class ConstantPush(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """A user's wrapper: a constant extra force on the cart (records its arguments)."""

    def __init__(self, env, force: float = 3.0):
        gym.utils.RecordConstructorArgs.__init__(self, force=force)
        gym.ActionWrapper.__init__(self, env)
        self.force = force

    def action(self, action):
        return np.asarray(action, np.float32) + np.float32(self.force)


class UnrecordedPush(gym.ActionWrapper):
    """The same wrapper without RecordConstructorArgs: gymnasium cannot rebuild it."""

    def action(self, action):
        return np.asarray(action, np.float32) + np.float32(3.0)


class ReorderedObservation(gym.ObservationWrapper):
    """Cart pole observed as [theta, omega, s, v] plus a constant: not the state, not its size."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float64)

    def observation(self, obs):
        return np.array([obs[2], obs[3], obs[0], obs[1], 1.0])


def reordered_to_state(obs):
    return np.array([obs[2], obs[3], obs[0], obs[1]])


class DictObservation(gym.ObservationWrapper):
    """Cart pole with a Dict observation, as goal-conditioned envs have."""

    def __init__(self, env):
        super().__init__(env)
        box = env.observation_space
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "desired_goal": gym.spaces.Box(-1.0, 1.0, (2,), np.float64)}
        )

    def observation(self, obs):
        return {"observation": np.asarray(obs, np.float64), "desired_goal": np.zeros(2)}


def dict_to_state(obs):
    return obs["observation"]


class Float32Observation(gym.ObservationWrapper):
    """Cart pole observed in float32, as most third-party envs are."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)

    def observation(self, obs):
        return np.asarray(obs, np.float32)


class RareKicks(gym.Wrapper):
    """A kick of +-2 m/s on the cart's velocity every 300th step (signs alternate), else nothing."""

    def __init__(self, env):
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.n_steps += 1
        if self.n_steps % 300 == 150:
            self.env.unwrapped.state[1] += 2.0 if (self.n_steps // 300) % 2 == 0 else -2.0
            obs = self.env.unwrapped.state.copy()
        return obs, reward, terminated, truncated, info


# --- an env that cannot be put into a state --------------------------------------------
class StubbornEnv(gym.Env):
    """A double integrator that always starts at p = 3, far outside X0, and hides its state."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = np.array([3.0, 0.0])
        return self._x.copy(), {}

    def step(self, action):
        u = float(np.clip(action[0], -1, 1))
        self._x = np.array([self._x[0] + 0.1 * self._x[1], self._x[1] + 0.1 * u])
        self._x += self.np_random.uniform(-0.01, 0.01, size=2)
        return self._x.copy(), 0.0, False, False, {}


# --- ODE models ------------------------------------------------------------------------
def double_integrator_ode(x, u, w):
    """Module level, so that an ODEModel built from it pickles."""
    return ca.vertcat(x[1], u[0]) + w


def double_integrator_ode_model():
    """The conftest's double integrator, built as an ODEModel (RK4 of the same ODE)."""
    from conftest import DoubleIntegrator

    return gym_litmus.ODEModel(double_integrator_ode, 2, 1, 2, 0.1, method="rk4", task=DoubleIntegrator().task)


class LightPendulumModel(PendulumModel):
    """Pendulum-v1 modelled with half its mass: the input acts twice as strongly as in the plant."""

    def f(self, x, u, w):
        thdot = x[1] + (3 * PENDULUM_G / 2 * ca.sin(x[0]) + 6.0 * u[0]) * self.dt
        return ca.vertcat(x[0] + thdot * self.dt, thdot) + w

    def __reduce__(self):
        return (LightPendulumModel, ())
