"""The protocol every world follows (gymnax style); see :mod:`acslwl_jax.engine.worlds`."""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

from acslwl_jax.types import Array


class StepInfo(NamedTuple):
    """What one world step reports besides the next observation (all False / zero after the end)."""

    done: Array  # bool: the episode has ended (at this step or before)
    bumped: Array  # bool: a restrictor shortened the move (the detour's BarrierImpact)
    action_value: Array  # float[2]: the continuous (s_f, s_a) drawn inside the chosen categories
    latent: Array  # bool: the world's true latent at this step (the model world's L; False elsewhere)


class World(Protocol):
    """The protocol every world follows (:mod:`acslwl_jax.engine.worlds`). A world's ``state`` has a
    bool field ``done``: the episode has ended (from then on ``step`` leaves the state unchanged)."""

    def reset(self, key: Array, params: Any) -> tuple[Array, Any]:
        """``(x_0 int32[4], state)`` of a new episode."""

    def step(self, key: Array, state: Any, action: Array, params: Any) -> tuple[Array, Any, StepInfo]:
        """``(x_next int32[4], state, info)`` after the agent's ``action`` (int32[2]); a no-op once done."""

    def position(self, state: Any) -> Array:
        """The agent centre, float[2] (zeros for worlds without positions)."""


__all__ = ["StepInfo", "World"]
