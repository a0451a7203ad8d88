"""Discretisation: observation bins and action categories (SPEC §1 "Discretisation"; Appendix).

* Depth ``D``: ``[0, d_max]`` in 5 equal bins, ``d_max = sqrt(width^2 + height^2)``; bin ``i``
  is ``[e_i, e_{i+1})`` and ``d_max`` itself falls in the last bin.
* Heading ``HA``: ``[-pi, pi]`` in 11 equal bins ([resolved] 11, not 9); bin 5 holds 0.
* ``BT``, ``TVF``: already binary.
* Step Forward ``SF``: 5 categories with edges ``SF_EDGES``; Step Aside ``SA``: 11 categories with
  edges ``SA_EDGES``. Category ``c`` is the interval ``[edge_c, edge_{c+1})`` (the last one also
  holds its upper edge in :func:`continuous_to_action`); the continuous value sent to the
  environment is drawn uniformly inside it.
* Joint action index ``sf * 11 + sa`` (55 joint actions).

Every function is pure, ``jit``- and ``vmap``-able, and works in float32 or float64: bin edges are
cast to the dtype of the value being binned, so a value equal to an edge (in that dtype) falls in
the bin that the edge opens.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.model.env import EnvParams, Observation, wrap_angle
from acslwl_jax.vocab import N_BT, N_D, N_HA, N_SA, N_SF, N_TVF, OBS_CARDS  # noqa: F401

Array = jax.Array

__all__ = [
    "HA_EDGES",
    "N_BT",
    "N_D",
    "N_HA",
    "N_SA",
    "N_SF",
    "N_TVF",
    "OBS_CARDS",
    "SA_EDGES",
    "SF_EDGES",
    "action_to_continuous",
    "continuous_to_action",
    "d_max",
    "depth_edges",
    "discretize_depth",
    "discretize_heading",
    "discretize_observation",
    "flat_action",
    "unflat_action",
]



def _frozen(values) -> np.ndarray:
    out = np.asarray(values, dtype=np.float64)
    out.setflags(write=False)
    return out


#: SF category edges (6,): category c = [SF_EDGES[c], SF_EDGES[c+1]).
SF_EDGES = _frozen([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
#: SA category edges (12,): category c = [SA_EDGES[c], SA_EDGES[c+1]).
SA_EDGES = _frozen([-2.5, -2.1, -1.6, -1.1, -0.7, -0.2, 0.2, 0.7, 1.1, 1.6, 2.1, 2.5])
#: HA bin edges (12,): -pi + 2 pi k / 11, k = 0..11.
HA_EDGES = _frozen(-math.pi + 2.0 * math.pi * np.arange(N_HA + 1) / N_HA)


def _as_float(x) -> Array:
    """``x`` as a jnp array of a floating dtype (integers -> the default float dtype)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _bin(x: Array, inner_edges: Array) -> Array:
    """Index of the bin ``[e_i, e_{i+1})`` holding ``x``, clipped to ``0..len(inner_edges)``.

    ``#{i : x >= inner_edges[i]}`` - below the first edge gives 0, above the last gives the last
    bin (so the top edge is in the last bin). ``float[...] -> int32[...]``.
    """
    return jnp.sum(x[..., None] >= inner_edges, axis=-1).astype(jnp.int32)


def d_max(params: EnvParams) -> Array:
    """``d_max = sqrt(width^2 + height^2)``, the arena diagonal (SPEC §1). Returns ``float[]``."""
    return jnp.sqrt(jnp.square(params.width) + jnp.square(params.height))


def depth_edges(params: EnvParams) -> Array:
    """The 6 depth bin edges ``d_max * i / 5``, ``i = 0..5``. Returns ``float[6]``."""
    return d_max(params) * (jnp.arange(N_D + 1) / N_D).astype(jnp.result_type(params.width))


def discretize_depth(depth: Array, params: EnvParams) -> Array:
    """Depth category: 5 equal bins on ``[0, d_max]``, ``d_max`` in the last, clipped (SPEC §1).

    Args:
      depth: ``float[...]`` continuous depth ``D``.
      params: the world (for ``d_max``).

    Returns:
      ``int32[...]`` in ``0..4``.
    """
    depth = _as_float(depth)
    edges = depth_edges(params).astype(depth.dtype)
    return _bin(depth, edges[1:-1])


def discretize_heading(heading: Array) -> Array:
    """Heading category: 11 equal bins on ``[-pi, pi]``; bin 5 is ``[-pi/11, pi/11)`` (SPEC §1).

    The angle is first wrapped to ``[-pi, pi]`` (headings are periodic), then binned against
    ``HA_EDGES`` and clipped to ``0..10`` (so ``pi`` is in bin 10, ``-pi`` in bin 0).

    Args:
      heading: ``float[...]`` heading angle in radians.

    Returns:
      ``int32[...]`` in ``0..10``.
    """
    heading = wrap_angle(_as_float(heading))
    return _bin(heading, jnp.asarray(HA_EDGES[1:-1], heading.dtype))


def discretize_observation(obs: Observation, params: EnvParams) -> Array:
    """Discrete observation ``(D, HA, BT, TVF)`` with cardinalities ``OBS_CARDS = (5, 11, 2, 2)``.

    Args:
      obs: :class:`acslwl_jax.model.env.Observation` (fields ``float[...]``/``int[...]``).
      params: the world (for ``d_max``).

    Returns:
      ``int32[..., 4]`` in the order D, HA, BT, TVF.
    """
    return jnp.stack(
        [
            discretize_depth(obs.depth, params),
            discretize_heading(obs.heading),
            jnp.clip(jnp.asarray(obs.tactile).astype(jnp.int32), 0, N_BT - 1),
            jnp.clip(jnp.asarray(obs.visual).astype(jnp.int32), 0, N_TVF - 1),
        ],
        axis=-1,
    )


def _category_bounds(cat: Array, edges: np.ndarray, dtype) -> tuple[Array, Array]:
    """``(lo, hi)`` of category ``cat`` (clipped to a valid index), as ``dtype`` arrays."""
    e = jnp.asarray(edges, dtype)
    cat = jnp.clip(jnp.asarray(cat).astype(jnp.int32), 0, len(edges) - 2)
    return e[cat], e[cat + 1]


def action_to_continuous(key: Array, action: Array) -> Array:
    """Draw the continuous action inside the chosen categories (SPEC §1, "Actions").

    ``s_f ~ U[SF_EDGES[sf], SF_EDGES[sf+1])``, ``s_a ~ U[SA_EDGES[sa], SA_EDGES[sa+1])``, with
    independent purpose keys ``key_sf, key_sa = split(key)``. The draw is clamped below the upper
    edge (round-off in ``lo + u (hi - lo)`` could otherwise reach it), so
    ``continuous_to_action(action_to_continuous(key, a)) == a`` exactly.

    Args:
      key: PRNG key.
      action: ``int[..., 2]`` categories ``(sf, sa)``; out-of-range values are clipped.

    Returns:
      ``float[..., 2]`` continuous ``(s_f, s_a)`` of the default float dtype.
    """
    action = jnp.asarray(action)
    dtype = jnp.result_type(float)
    key_sf, key_sa = jax.random.split(key)
    shape = action.shape[:-1]
    out = []
    for k, cat, edges in ((key_sf, action[..., 0], SF_EDGES), (key_sa, action[..., 1], SA_EDGES)):
        lo, hi = _category_bounds(cat, edges, dtype)
        u = jax.random.uniform(k, shape, dtype, lo, hi)
        out.append(jnp.clip(u, lo, jnp.nextafter(hi, lo)))
    return jnp.stack(out, axis=-1)


def continuous_to_action(value: Array) -> Array:
    """Categories containing continuous ``(s_f, s_a)`` values (inverse of the category map).

    ``sf = #{i in 1..4 : s_f >= SF_EDGES[i]}``, ``sa = #{i in 1..10 : s_a >= SA_EDGES[i]}``:
    values below the first edge map to category 0 and the upper edge (2.5) to the last category.

    Args:
      value: ``float[..., 2]`` continuous ``(s_f, s_a)``.

    Returns:
      ``int32[..., 2]`` categories ``(sf, sa)``.
    """
    value = _as_float(value)
    sf = _bin(value[..., 0], jnp.asarray(SF_EDGES[1:-1], value.dtype))
    sa = _bin(value[..., 1], jnp.asarray(SA_EDGES[1:-1], value.dtype))
    return jnp.stack([sf, sa], axis=-1)


def flat_action(sf, sa):
    """Joint action index ``sf * 11 + sa`` in ``0..54`` (shape-preserving, ``int[...]``)."""
    return sf * N_SA + sa


def unflat_action(i):
    """Inverse of :func:`flat_action`: ``(i // 11, i % 11)`` (each ``int[...]`` like ``i``)."""
    return i // N_SA, i % N_SA
