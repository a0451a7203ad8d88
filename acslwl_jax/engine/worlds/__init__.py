"""The worlds an agent can meet, behind one protocol (gymnax style), and the registry of ``env.kind``.

A world is a frozen (hashable, static) object with three pure methods of ONE agent::

    reset(key, params)                  -> (x_0, state)             x_0: int32[4] observation (D, HA, BT, TVF)
    step(key, state, action, params)    -> (x_next, state, info)    action: int32[2] categories (SF, SA)
    position(state)                     -> float[2]                 the agent centre (zeros without positions)

``params`` is the world's numeric pytree (traced), ``state`` what changes every step (a pytree with
a bool field ``done``), ``info`` a :class:`StepInfo`. A world ends its episode itself (``info.done``)
and from then on leaves its state unchanged, so a rollout can run every agent for ``t_max`` steps
in lock-step and mask the steps after the end. The agent (its policy and the surprise of what it
observes) is not part of a world: :func:`acslwl_jax.engine.rollout.record` runs any world with any
agent.

=================  ===========================================================  ===================
``env.kind``       world                                                        params
=================  ===========================================================  ===================
``detour``         :class:`~acslwl_jax.engine.worlds.detour.Detour`: the fence   ``EnvParams``
                   and the restrictors of SPEC §1, observations discretised
``model_world``    :class:`~acslwl_jax.engine.worlds.model_world.ModelWorld`:   ``WorldParams``
                   next observations sampled from a known DDN (validity studies)
=================  ===========================================================  ===================
"""

from __future__ import annotations

from acslwl_jax.engine.worlds import detour, model_world
from acslwl_jax.engine.worlds.protocol import StepInfo, World


def world_of(kind: str, episodic: bool = True, sensor_noise: float = 0.0, actuator_noise: float = 0.0,
             patch_box: tuple | None = None, patch_factor: float = 1.0) -> World:
    """The world of ``env.kind`` (``episodic=False``: the model world never ends an episode; the noise
    levels ``env.sensor_noise`` / ``env.actuator_noise`` and the patch ``env.patch_box`` (None: none),
    ``env.patch_factor`` apply to the detour world)."""
    if kind == "detour":
        if sensor_noise or actuator_noise or patch_box is not None:
            return detour.Detour(sensor_noise=float(sensor_noise), actuator_noise=float(actuator_noise),
                                 patch_box=None if patch_box is None else tuple(map(float, patch_box)),
                                 patch_factor=float(patch_factor) if patch_box is not None else 1.0)
        return detour.DETOUR
    if kind == "model_world":
        return model_world.ModelWorld(episodic=episodic)
    raise ValueError(f"env.kind must be detour or model_world, got {kind!r}")


__all__ = ["StepInfo", "World", "detour", "model_world", "world_of"]
