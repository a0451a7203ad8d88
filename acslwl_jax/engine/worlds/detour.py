"""The detour (SPEC §1) as a :mod:`world <acslwl_jax.engine.worlds>`: the physics of
:mod:`acslwl_jax.model.env` seen through the discretisation of :mod:`acslwl_jax.model.spaces`.

A step draws the continuous action inside the agent's categories (``spaces.action_to_continuous``
with ``key_act``), moves the agent through BarrierImpact and MapBounds (``env.step`` with
``key_env``; the dynamics are deterministic) and observes the new position. The observation at t
is the one the previous step returned (or the reset's), never recomputed.

Noise (issue #24, beyond the paper; 0 = the paper, the default, and then the code path of the
noiseless world is the one that runs, bit for bit):

* ``sensor_noise = s``: the agent reads ``D + s w_D n_1`` and ``wrap(HA + s w_HA n_2)`` before
  discretisation, ``n_i ~ N(0, 1)``, with ``w_D = d_max / 5`` and ``w_HA = 2 pi / 11`` the bin widths
  (so ``s`` is in bins); BT and TVF (a touch, the target in view) stay exact, computed from the
  true position. The world itself is unchanged: only what the agent observes is noisy.
* ``actuator_noise = s``: the executed action value is ``clip(v + s n, bounds)`` per component,
  ``n ~ N(0, 1)`` in distance units, clipped to the action space (``s_f in [0, 2.5]``,
  ``s_a in [-2.5, 2.5]``); the agent's recorded action stays its chosen category.

The noise is drawn from ``key_env`` of the step (and ``fold_in(key, 1)`` at reset), keys no other
draw uses, so every other random number of the seed is the same with and without noise.

A second latent cause (issue #24, beyond the paper; off by default): with ``patch_box = (x0, y0, x1,
y1)`` a step that starts with the agent's centre in the closed box carries out only
``patch_factor`` of its forward component (the Step Forward value sent to ``env.step``; the Step
Aside is unchanged). Nothing the agent observes marks the patch: only its effect on D and HA. The
step's ``info.latent`` is True at such a step with a forward move (the world's true latent, as the
model world's), so traced seeds show where the patch acted. A box the agent never enters changes
nothing (the factor multiplies by 1).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from acslwl_jax.engine.worlds.protocol import StepInfo
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces
from acslwl_jax.types import Array


@dataclasses.dataclass(frozen=True)
class Detour:
    """The detour world; ``params`` is :class:`~acslwl_jax.model.env.EnvParams`, ``state`` an
    :class:`~acslwl_jax.model.env.EnvState`. ``sensor_noise`` / ``actuator_noise``: the SDs of the
    module docstring (static: 0 compiles the noiseless world)."""

    sensor_noise: float = 0.0
    actuator_noise: float = 0.0
    patch_box: tuple | None = None  # (x0, y0, x1, y1) of the patch (None: no patch)
    patch_factor: float = 1.0  # share of a forward step carried out in the patch

    def reset(self, key: Array, params: env_lib.EnvParams) -> tuple[Array, env_lib.EnvState]:
        """The start (``env.reset``) and its discretised observation, int32[4]."""
        state = env_lib.reset(key, params)
        return self._observe(jax.random.fold_in(key, 1), state, params), state

    def step(self, key: Array, state: env_lib.EnvState, action: Array, params: env_lib.EnvParams):
        """One move (keys ``key_act, key_env = split(key)``): ``(x_next int32[4], state, StepInfo)``."""
        key_act, key_env = jax.random.split(key)
        value = spaces.action_to_continuous(key_act, action)
        key_sense = key_env
        if self.actuator_noise:
            key_move, key_sense = jax.random.split(key_env)
            value = self.noisy_action(key_move, value)
        moved, latent = (value, jnp.zeros((), bool)) if self.patch_box is None else self.patched(state, value)
        new_state, info = env_lib.step(key_env, state, moved, params)
        return self._observe(key_sense, new_state, params), new_state, StepInfo(
            done=new_state.done, bumped=info.bumped, action_value=value, latent=latent)

    def patched(self, state: env_lib.EnvState, value: Array) -> tuple[Array, Array]:
        """The action value the world carries out in the patch and whether the patch acted:
        ``(float[2], bool)``; the forward value times ``patch_factor`` when the centre is in the box."""
        x0, y0, x1, y1 = self.patch_box
        pos = state.pos
        inside = (pos[0] >= x0) & (pos[0] <= x1) & (pos[1] >= y0) & (pos[1] <= y1)
        forward = jnp.where(inside, value[0] * jnp.asarray(self.patch_factor, value.dtype), value[0])
        return value.at[0].set(forward), inside & ~state.done & (value[0] > 0)

    def noisy_action(self, key: Array, value: Array) -> Array:
        """``clip(value + actuator_noise * n, bounds)`` per component (float[2] -> float[2])."""
        noisy = value + self.actuator_noise * jax.random.normal(key, value.shape, value.dtype)
        lo = jnp.asarray([spaces.SF_EDGES[0], spaces.SA_EDGES[0]], value.dtype)
        hi = jnp.asarray([spaces.SF_EDGES[-1], spaces.SA_EDGES[-1]], value.dtype)
        return jnp.clip(noisy, lo, hi)

    def _observe(self, key: Array, state: env_lib.EnvState, params: env_lib.EnvParams) -> Array:
        if not self.sensor_noise:
            return observe(state, params)
        obs = env_lib.observe(state, params)
        n = jax.random.normal(key, (2,), obs.depth.dtype)
        w_d = spaces.d_max(params) / spaces.N_D
        w_ha = 2.0 * math.pi / spaces.N_HA
        noisy = obs._replace(depth=obs.depth + self.sensor_noise * w_d * n[0],
                             heading=env_lib.wrap_angle(obs.heading + self.sensor_noise * w_ha * n[1]))
        return spaces.discretize_observation(noisy, params)

    def position(self, state: env_lib.EnvState) -> Array:
        """The agent centre, float[2]."""
        return state.pos


def observe(state: env_lib.EnvState, params: env_lib.EnvParams) -> Array:
    """The discretised observation (D, HA, BT, TVF) of a state, int32[4]."""
    return spaces.discretize_observation(env_lib.observe(state, params), params)


DETOUR = Detour()

__all__ = ["DETOUR", "Detour", "observe"]
