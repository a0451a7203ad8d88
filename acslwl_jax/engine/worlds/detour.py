"""The detour (SPEC §1) as a :mod:`world <acslwl_jax.engine.worlds>`: the physics of
:mod:`acslwl_jax.model.env` seen through the discretisation of :mod:`acslwl_jax.model.spaces`.

A step draws the continuous action inside the agent's categories (``spaces.action_to_continuous``
with ``key_act``), moves the agent through BarrierImpact and MapBounds (``env.step`` with
``key_env``; the dynamics are deterministic) and observes the new position. The observation at t
is the one the previous step returned (or the reset's), never recomputed.
"""

from __future__ import annotations

import dataclasses

import jax

from acslwl_jax.engine.worlds.protocol import StepInfo
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces
from acslwl_jax.types import Array


@dataclasses.dataclass(frozen=True)
class Detour:
    """The detour world; ``params`` is :class:`~acslwl_jax.model.env.EnvParams`, ``state`` an
    :class:`~acslwl_jax.model.env.EnvState`."""

    def reset(self, key: Array, params: env_lib.EnvParams) -> tuple[Array, env_lib.EnvState]:
        """The start (``env.reset``) and its discretised observation, int32[4]."""
        state = env_lib.reset(key, params)
        return observe(state, params), state

    def step(self, key: Array, state: env_lib.EnvState, action: Array, params: env_lib.EnvParams):
        """One move (keys ``key_act, key_env = split(key)``): ``(x_next int32[4], state, StepInfo)``."""
        key_act, key_env = jax.random.split(key)
        value = spaces.action_to_continuous(key_act, action)
        new_state, info = env_lib.step(key_env, state, value, params)
        return observe(new_state, params), new_state, StepInfo(
            done=new_state.done, bumped=info.bumped, action_value=value, latent=jax.numpy.zeros((), bool))

    def position(self, state: env_lib.EnvState) -> Array:
        """The agent centre, float[2]."""
        return state.pos


def observe(state: env_lib.EnvState, params: env_lib.EnvParams) -> Array:
    """The discretised observation (D, HA, BT, TVF) of a state, int32[4]."""
    return spaces.discretize_observation(env_lib.observe(state, params), params)


DETOUR = Detour()

__all__ = ["DETOUR", "Detour", "observe"]
