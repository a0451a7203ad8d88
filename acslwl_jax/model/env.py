"""The detour environment (SPEC §1; paper §3.2, §3.3 and the Technical Appendix).

A square agent (axis-aligned, side ``agent_side``) moves in the arena ``[0, width] x [0, height]``
towards a target. A fence of spikes (the *barrier*) stands between start and target; the only way
past is around its open end. The environment is a pure function of explicit inputs:

* ``reset(key, params) -> EnvState``
* ``step(key, state, action, params) -> (EnvState, StepInfo)``
* ``observe(state, params) -> Observation``

``params`` is a frozen pytree (:class:`EnvParams`); its array leaves may be vmapped over (e.g. a
grid of geometries), while the number of spikes ``K`` (a shape) is static. No function branches in
Python on a traced value, so everything is ``jit``- and ``vmap``-able.

Restrictors (SPEC §1, Appendix):

* **BarrierImpact** - an exact swept-box test. The moving square (half-side ``r``) against an
  axis-aligned spike segment is equivalent to the moving centre point against the Minkowski sum
  *square (+) segment*, an axis-aligned box ``[lo, hi]``. A move ``p -> p + d`` is shortened to the
  first contact time ``t* = min_k t_k`` at which the centre would enter the *open* box of spike
  ``k`` (touching is allowed), computed by the slab method with tolerance ``1e-9``.
* **MapBounds** - a move (after BarrierImpact) that would put the centre outside the closed arena
  is not carried out at all.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

#: Contact tolerance of the slab test (SPEC §1, "Contact is resolved with a tolerance of 1e-9").
CONTACT_TOL = 1e-9
# Finite stand-in for +-infinity in the slab test (keeps every intermediate finite).
_BIG = 1e30

__all__ = [
    "CONTACT_TOL",
    "EnvParams",
    "EnvState",
    "Observation",
    "StepInfo",
    "barrier_impact",
    "fence_boxes",
    "fence_is_one_box",
    "make_env_params",
    "map_bounds",
    "observe",
    "reset",
    "spike_boxes",
    "spike_distances",
    "spike_geometry",
    "step",
    "tactile_distance",
    "wrap_angle",
]


# --------------------------------------------------------------------------------------------
# Parameters and state
# --------------------------------------------------------------------------------------------


def _float_dtype():
    """The canonical default float dtype (float32, or float64 under ``jax_enable_x64``)."""
    return jnp.result_type(float)


def _farr(x) -> Array:
    """A jnp array of the canonical default float dtype."""
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=_float_dtype())


def spike_geometry(
    barrier_start=(4.5, 1.5),
    barrier_end=(4.5, 15.0),
    spike_gap: float = 0.5,
    spike_length: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Spike segments and centres of an axis-aligned barrier (SPEC §1, "Spikes [resolved]").

    Host-side (NumPy, float64), called before tracing. Spike centres lie on the barrier segment
    ``b0 -> b1``, every ``spike_gap`` from ``b0``: ``c_k = b0 + k * gap * (b1 - b0) / |b1 - b0|``
    for ``k = 0 .. K-1`` with ``K = floor(|b1 - b0| / gap + 1e-9) + 1`` (``b1`` itself included
    within 1e-9). Each spike is a segment of length ``spike_length`` perpendicular to the barrier,
    centred on ``c_k``. Default: 28 spikes at (4.5, 1.5 + 0.5 k), x in [4.25, 4.75].

    Args:
      barrier_start: ``(x, y)`` of the barrier's first end (``env.barrier_start``).
      barrier_end: ``(x, y)`` of its other end (``env.barrier_end``).
      spike_gap: spike separation, > 0 (``env.spike_gap``).
      spike_length: spike length, >= 0 (``env.spike_length``).

    Returns:
      ``(spikes, centres)``: ``float64[K, 4]`` segments ``(x0, y0, x1, y1)`` and
      ``float64[K, 2]`` centres.

    Raises:
      ValueError: naming the config key, if the barrier is not a non-empty axis-aligned segment
        or the spike gap/length is invalid.
    """
    b0 = np.asarray(barrier_start, dtype=np.float64).reshape(-1)
    b1 = np.asarray(barrier_end, dtype=np.float64).reshape(-1)
    if b0.shape != (2,) or not np.all(np.isfinite(b0)):
        raise ValueError(f"env.barrier_start must be a finite point (x, y), got {barrier_start!r}")
    if b1.shape != (2,) or not np.all(np.isfinite(b1)):
        raise ValueError(f"env.barrier_end must be a finite point (x, y), got {barrier_end!r}")
    vertical = b0[0] == b1[0]
    horizontal = b0[1] == b1[1]
    if vertical == horizontal:  # diagonal, or both equal (an empty segment)
        raise ValueError(
            "env.barrier_start/env.barrier_end must span a non-empty axis-aligned (vertical or "
            f"horizontal) segment, got env.barrier_start={tuple(b0)}, env.barrier_end={tuple(b1)}"
        )
    if not (math.isfinite(spike_gap) and spike_gap > 0):
        raise ValueError(f"env.spike_gap must be > 0, got {spike_gap!r}")
    if not (math.isfinite(spike_length) and spike_length >= 0):
        raise ValueError(f"env.spike_length must be >= 0, got {spike_length!r}")
    length = float(np.linalg.norm(b1 - b0))
    k_count = int(math.floor(length / spike_gap + 1e-9)) + 1
    unit = (b1 - b0) / length
    centres = b0[None, :] + spike_gap * np.arange(k_count, dtype=np.float64)[:, None] * unit
    normal = np.array([-unit[1], unit[0]])  # perpendicular to the barrier (axis-aligned)
    half = 0.5 * spike_length * np.abs(normal)
    spikes = np.concatenate([centres - half, centres + half], axis=1)
    return spikes, centres


def _default_spikes() -> Array:
    return _farr(spike_geometry()[0])


def _default_centres() -> Array:
    return _farr(spike_geometry()[1])


def _scalar(value: float):
    return dataclasses.field(default_factory=lambda: _farr(value))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class EnvParams:
    """Numeric parameters of the detour world (SPEC §1 table); a frozen pytree.

    Every field is an array leaf of the default float dtype, so a batch of worlds can be vmapped
    over. The number of spikes ``K`` is a static shape. ``EnvParams()`` gives the paper's world
    and equals ``make_env_params()``; build other worlds with :func:`make_env_params`.
    """

    width: Array = _scalar(10.0)  # float[]   arena x extent, x in [0, width]   (env.width)
    height: Array = _scalar(15.0)  # float[]  arena y extent, y in [0, height]  (env.height)
    target: Array = dataclasses.field(  # float[2]  target position              (env.target)
        default_factory=lambda: _farr((10.0, 7.5)))
    start: Array = dataclasses.field(  # float[2]  agent start centre            (env.start)
        default_factory=lambda: _farr((1.0, 7.5)))
    orientation: Array = _scalar(0.0)  # float[]  heading a in radians     (env.orientation)
    agent_side: Array = _scalar(0.75)  # float[]  side of the agent square   (env.agent_side)
    barrier: Array = _scalar(1.0)  # float[]  1 = fence present, 0 = barrier-free (env.barrier)
    spikes: Array = dataclasses.field(  # float[K, 4]  spike segments (x0, y0, x1, y1)
        default_factory=_default_spikes)
    spike_centres: Array = dataclasses.field(  # float[K, 2]  spike centre points (for BT)
        default_factory=_default_centres)
    tactile_range: Array = _scalar(2.0)  # float[]  BT threshold, inf-norm (env.tactile_range)
    visual_range: Array = _scalar(2.0)  # float[]  TVF depth threshold     (env.visual_range)
    reach_radius: Array = _scalar(0.5)  # float[]  episode ends at D <= this (env.reach_radius)
    bounds_clip: Array = _scalar(0.0)  # float[]  0 = MapBounds skips (SPEC), 1 = clips (env.map_bounds)
    # Static (not a leaf): the spikes' Minkowski boxes overlap, so BarrierImpact tests their union,
    # one box (see fence_is_one_box). Set by make_env_params; True for the paper's world.
    one_box: bool = dataclasses.field(default=True, metadata=dict(static=True))
    # Static: the axis along which the spike centres are evenly spaced (1: a vertical fence, the
    # paper's; 0: a horizontal one), so BT's nearest centre is found in closed form
    # (tactile_distance); -1: any other set of centres (the distance to each of them).
    fence_axis: int = dataclasses.field(default=1, metadata=dict(static=True))

    @property
    def num_spikes(self) -> int:
        """Static number of spikes ``K``."""
        return self.spikes.shape[-2]


def make_env_params(
    width: float = 10.0,
    height: float = 15.0,
    target=(10.0, 7.5),
    start=(1.0, 7.5),
    orientation: float = 0.0,
    agent_side: float = 0.75,
    barrier: bool | float = True,
    barrier_start=(4.5, 1.5),
    barrier_end=(4.5, 15.0),
    spike_gap: float = 0.5,
    spike_length: float = 0.5,
    tactile_range: float = 2.0,
    visual_range: float = 2.0,
    reach_radius: float = 0.5,
    map_bounds: str = "skip",
) -> EnvParams:
    """Build :class:`EnvParams` on the host (plain Python/NumPy, before tracing). SPEC §1.

    The spikes are derived from the barrier segment by :func:`spike_geometry` (same count ``K``
    whether or not ``barrier`` is set, so worlds with and without the fence share shapes).

    Args:
      width, height: arena extent (``env.width``, ``env.height``).
      target, start: ``(x, y)`` of the target and of the agent's start centre.
      orientation: agent heading ``a`` in radians (``env.orientation``, 0 in the paper).
      agent_side: side of the agent's axis-aligned square (``env.agent_side``).
      barrier: fence present (truthy -> 1.0) or barrier-free world (0.0) (``env.barrier``).
      barrier_start, barrier_end: ends of the axis-aligned barrier segment.
      spike_gap, spike_length: spike separation and length (``env.spike_gap``, ...).
      tactile_range: BT threshold on ``min_k ||pos - c_k||_inf`` (``env.tactile_range``).
      visual_range: TVF threshold on the depth (``env.visual_range``).
      reach_radius: the target counts as reached at ``D <= reach_radius``.

    Returns:
      the frozen :class:`EnvParams` pytree (leaves of the default float dtype).

    Raises:
      ValueError: naming ``env.barrier_start``/``env.barrier_end`` if the barrier is not
        axis-aligned, or naming the key of another invalid geometry value.
    """
    spikes, centres = spike_geometry(barrier_start, barrier_end, spike_gap, spike_length)
    for key, value in (("env.target", target), ("env.start", start)):
        if np.asarray(value, dtype=np.float64).shape != (2,):
            raise ValueError(f"{key} must be a point (x, y), got {value!r}")
    for key, value in (("env.width", width), ("env.height", height),
                       ("env.agent_side", agent_side)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{key} must be a finite number > 0, got {value!r}")
    return EnvParams(
        one_box=fence_is_one_box(spikes, spike_gap, agent_side),
        fence_axis=1 if float(barrier_start[0]) == float(barrier_end[0]) else 0,
        width=_farr(width),
        height=_farr(height),
        target=_farr(target),
        start=_farr(start),
        orientation=_farr(orientation),
        agent_side=_farr(agent_side),
        barrier=_farr(1.0 if bool(barrier) else 0.0),
        spikes=_farr(spikes),
        spike_centres=_farr(centres),
        tactile_range=_farr(tactile_range),
        visual_range=_farr(visual_range),
        reach_radius=_farr(reach_radius),
        bounds_clip=_farr(_bounds_mode(map_bounds)),
    )


def fence_is_one_box(spikes: np.ndarray, spike_gap: float, agent_side: float) -> bool:
    """Whether the union of the spikes' open Minkowski boxes is one open box (host side, static).

    The boxes of an axis-aligned fence (see :func:`spike_boxes`) are equal across the fence and
    span ``c_k +- agent_side / 2`` along it, so consecutive open boxes overlap iff
    ``spike_gap < agent_side``; shrunk by the contact tolerance on every side (as in
    :func:`barrier_impact`) they still overlap iff ``spike_gap < agent_side - 2 tol``. Then the
    union of the (shrunk) open boxes is the open box ``(min_k lo_k, max_k hi_k)`` and the first
    contact with the fence is the first contact with that box: one slab test instead of K.
    A fence of one spike is its own box.
    """
    k = np.asarray(spikes).shape[0]
    return bool(k <= 1 or float(spike_gap) < float(agent_side) - 2 * CONTACT_TOL)


def _bounds_mode(map_bounds: str) -> float:
    if map_bounds not in ("skip", "clip"):
        raise ValueError(f"env.map_bounds must be skip or clip, got {map_bounds!r}")
    return 1.0 if map_bounds == "clip" else 0.0


class EnvState(NamedTuple):
    """What changes every step (one agent)."""

    pos: Array  # float[2]   agent centre (x, y)
    t: Array  # int32[]   number of steps taken (frozen once done)
    done: Array  # bool[]   target reached (the episode has ended)
    bumps: Array  # int32[]   number of steps in which BarrierImpact shortened a move


class StepInfo(NamedTuple):
    """What happened in one step (all False / zero for the no-op step of a done state)."""

    bumped: Array  # bool[]  BarrierImpact shortened SF or SA this step (a bump)
    bumped_forward: Array  # bool[]  BarrierImpact shortened the SF component
    bumped_aside: Array  # bool[]  BarrierImpact shortened the SA component
    skipped_forward: Array  # bool[]  MapBounds skipped the SF component
    skipped_aside: Array  # bool[]  MapBounds skipped the SA component
    reached: Array  # bool[]  this step ended the episode (D <= reach_radius after it)
    executed: Array  # float[2]  actual displacement lengths (forward, aside) after restrictors


class Observation(NamedTuple):
    """Continuous observations of the true state (SPEC §1, "Observations")."""

    depth: Array  # float[]  D = ||target - pos||_2
    heading: Array  # float[]  HA = wrap(atan2(dy, dx) - a) in [-pi, pi]
    tactile: Array  # int32[]  BT in {0, 1}
    visual: Array  # int32[]  TVF in {0, 1}


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def wrap_angle(angle: Array) -> Array:
    """Wrap an angle to [-pi, pi]: ``angle - 2 pi round(angle / (2 pi))``.

    Exact (returns the input unchanged) for angles already in [-pi, pi]; ``+-pi`` stay as they
    are (round half to even). Shape-preserving: ``float[...] -> float[...]``.
    """
    angle = jnp.asarray(angle)
    if not jnp.issubdtype(angle.dtype, jnp.floating):
        angle = angle.astype(_float_dtype())
    two_pi = jnp.asarray(2.0 * math.pi, angle.dtype)
    return angle - two_pi * jnp.round(angle / two_pi)


def spike_boxes(params: EnvParams) -> tuple[Array, Array]:
    """Minkowski sums *agent square (+) spike segment*: axis-aligned boxes ``[lo_k, hi_k]``.

    With ``r = agent_side / 2``: ``lo_k = min(seg_k) - r``, ``hi_k = max(seg_k) + r`` per axis
    (exact for axis-aligned segments). The agent's open square overlaps spike ``k`` iff its
    centre lies in the open box ``(lo_k, hi_k)``.

    Returns:
      ``(lo, hi)``, each ``float[K, 2]``.
    """
    r = 0.5 * params.agent_side
    s = params.spikes  # (K, 4)
    a, b = s[..., 0:2], s[..., 2:4]
    return jnp.minimum(a, b) - r, jnp.maximum(a, b) + r


def fence_boxes(params: EnvParams) -> tuple[Array, Array]:
    """The boxes BarrierImpact tests: the K spike boxes, or their union when ``params.one_box``.

    Returns:
      ``(lo, hi)``, each ``float[K, 2]``, or ``float[1, 2]`` (``min_k lo_k``, ``max_k hi_k``).
    """
    lo, hi = spike_boxes(params)
    if params.one_box:
        return jnp.min(lo, axis=-2, keepdims=True), jnp.max(hi, axis=-2, keepdims=True)
    return lo, hi


def _norm2(v: Array) -> Array:
    """Euclidean norm over the last axis (float[..., 2] -> float[...])."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1))


def _depth(pos: Array, params: EnvParams) -> Array:
    """D = ||target - pos||_2 (float[2] -> float[])."""
    return _norm2(params.target - pos)


# --------------------------------------------------------------------------------------------
# Restrictors
# --------------------------------------------------------------------------------------------


def barrier_impact(pos: Array, displacement: Array, params: EnvParams
                   ) -> tuple[Array, Array, Array]:
    """BarrierImpact: shorten a straight move to its first contact with a spike (SPEC §1).

    Slab test of the moving centre ``p + t d`` (t in [0, 1]) against each Minkowski box
    ``(lo_k, hi_k)`` (see :func:`spike_boxes`), shrunk by ``tol = 1e-9`` on every side so that
    touching is allowed. Per axis ``i``:

    * ``d_i != 0``: the centre is inside the slab for ``t`` in ``(t_near_i, t_far_i)``, the sorted
      pair ``((lo_i - p_i) / d_i, (hi_i - p_i) / d_i)``;
    * ``d_i == 0``: always inside if ``lo_i + tol < p_i < hi_i - tol``, never otherwise.

    The move enters box ``k`` iff ``t_in = max_i t_near_i < t_out = min_i t_far_i``,
    ``t_in < 1`` and ``t_out > 0`` (or, guarding against round-off, if the end point ``p + d`` is
    strictly inside the box). The move is shortened to ``t* = min_k clip(t_in_k, 0, 1)`` over the
    entered boxes, and the coordinate on the entry axis of the first box is snapped exactly onto
    its face, so a stopped agent touches the fence and can slide along it. A zero displacement
    or ``params.barrier == 0`` never bumps. Divisions are ``jnp.where``-guarded (no NaN/inf).

    When ``params.one_box`` (``spike_gap < agent_side``, :func:`fence_is_one_box`) the K boxes are
    replaced by their union, one box (:func:`fence_boxes`): the same first contact, the same
    snapped face (the union's faces are faces of its end boxes, bit for bit), K times less work;
    ``tests/test_env.py`` checks it against the K-box test on random moves.

    Args:
      pos: ``float[2]`` centre before the move.
      displacement: ``float[2]`` intended move ``d``.
      params: the world.

    Returns:
      ``(new_pos, fraction, bumped)``: ``float[2]`` centre after the move, ``float[]`` ``t*``
      (1 if unobstructed), ``bool[]`` whether the move was shortened (a bump).
    """
    pos = jnp.asarray(pos)
    d = jnp.asarray(displacement, pos.dtype)
    lo, hi = fence_boxes(params)  # (K, 2) each, or (1, 2) for one box
    lo_s, hi_s = lo + CONTACT_TOL, hi - CONTACT_TOL
    p = pos[None, :]  # (1, 2)
    moving = d != 0  # (2,)
    safe_d = jnp.where(moving, d, jnp.ones_like(d))[None, :]
    # Multiply by the reciprocal, as XLA rewrites a division by a broadcast (the K-box case):
    # written out, the K-box and the one-box test round identically.
    inv_d = 1.0 / safe_d
    t1 = (lo_s - p) * inv_d  # (K, 2)
    t2 = (hi_s - p) * inv_d
    inside_static = (p > lo_s) & (p < hi_s)  # (K, 2)
    big = jnp.asarray(_BIG, pos.dtype)
    t_near = jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside_static, -big, big))
    t_far = jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside_static, big, -big))
    t_in = jnp.max(t_near, axis=-1)  # (K,)
    t_out = jnp.min(t_far, axis=-1)  # (K,)
    crosses = (t_in < t_out) & (t_in < 1) & (t_out > 0)
    end = pos + d
    end_inside = jnp.all((end[None, :] > lo_s) & (end[None, :] < hi_s), axis=-1)  # (K,)
    active = jnp.any(moving) & (params.barrier > 0.5)
    hit = (crosses | end_inside) & active  # (K,)
    t_k = jnp.where(hit, jnp.clip(t_in, 0.0, 1.0), jnp.asarray(2.0, pos.dtype))
    first = jnp.argmin(t_k)
    bumped = jnp.any(hit)
    fraction = jnp.where(bumped, jnp.minimum(t_k[first], 1.0), jnp.ones((), pos.dtype))
    new_pos = pos + fraction * d
    # Snap the entry-axis coordinate onto the face of the first box hit (never backwards).
    entry_axis = jnp.argmax(t_near[first])
    face = jnp.where(d > 0, lo[first], hi[first])  # (2,)
    snapped = jnp.where(d > 0, jnp.maximum(face, pos), jnp.minimum(face, pos))
    on_entry_axis = jnp.arange(2) == entry_axis
    new_pos = jnp.where(bumped & on_entry_axis & moving, snapped, new_pos)
    return new_pos, fraction, bumped


def map_bounds(pos: Array, new_pos: Array, params: EnvParams) -> tuple[Array, Array]:
    """MapBounds: skip a move whose end lies outside the closed arena (SPEC §1).

    ``skipped = not (0 <= x' <= width and 0 <= y' <= height)``; the result is ``pos`` if
    skipped, else ``new_pos`` (the bounds themselves are inside). With the variant
    ``env.map_bounds=clip`` (``params.bounds_clip = 1``) an outside end is clipped to the arena
    instead (``skipped`` still reports that the move left it).

    Args:
      pos: ``float[2]`` centre before the move component.
      new_pos: ``float[2]`` centre after it (after BarrierImpact).
      params: the world.

    Returns:
      ``(pos_out, skipped)``: ``float[2]`` and ``bool[]``.
    """
    upper = jnp.stack([params.width, params.height]).astype(new_pos.dtype)
    inside = jnp.all((new_pos >= 0) & (new_pos <= upper))
    # The named variant env.map_bounds=clip stops the move at the wall instead of skipping it.
    clipped = jnp.clip(new_pos, 0.0, upper)
    out = jnp.where(inside, new_pos, jnp.where(params.bounds_clip > 0.5, clipped, pos))
    return out, jnp.logical_not(inside)


# --------------------------------------------------------------------------------------------
# reset / step / observe
# --------------------------------------------------------------------------------------------


def reset(key: Array, params: EnvParams) -> EnvState:
    """Start state: ``pos = params.start``, ``t = 0``, not done, no bumps.

    Args:
      key: PRNG key (unused: the start is deterministic; accepted for the common signature).
      params: the world.

    Returns:
      :class:`EnvState` with ``pos`` float[2] and int32/bool scalars.
    """
    del key
    return EnvState(
        pos=jnp.asarray(params.start),
        t=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), bool),
        bumps=jnp.zeros((), jnp.int32),
    )


def step(key: Array, state: EnvState, action: Array, params: EnvParams
         ) -> tuple[EnvState, StepInfo]:
    """One environment step (SPEC §1, "Actions" and "Restrictors"; paper §3.3).

    With heading ``a`` and ``action = (s_f, s_a)``:

    1. Step Forward: ``d_f = s_f (cos a, sin a)`` through BarrierImpact, then MapBounds.
    2. Step Aside: ``d_a = s_a (cos(a - pi/2), sin(a - pi/2)) = s_a (sin a, -cos a)`` from the
       position after step 1, through BarrierImpact, then MapBounds ([resolved] formula: with
       ``a = 0`` positive ``s_a`` moves toward -y).

    Then ``reached = D <= reach_radius``, ``done |= reached``, ``t += 1`` and ``bumps += 1`` if
    either component bumped. A state that is already done is returned unchanged (``pos``, ``t``,
    ``bumps``, ``done``) with an all-False/zero ``StepInfo``. The action is used as given (the
    spaces module samples it inside ``s_f in [0, 2.5]``, ``s_a in [-2.5, 2.5]``).

    Args:
      key: PRNG key (unused: the dynamics are deterministic).
      state: :class:`EnvState` before the step.
      action: ``float[2]`` continuous ``(s_f, s_a)``.
      params: the world.

    Returns:
      ``(new_state, info)``: :class:`EnvState` and :class:`StepInfo`.
    """
    del key
    pos = jnp.asarray(state.pos)
    action = jnp.asarray(action, pos.dtype)
    a = jnp.asarray(params.orientation, pos.dtype)
    u_forward = jnp.stack([jnp.cos(a), jnp.sin(a)])
    u_aside = jnp.stack([jnp.sin(a), -jnp.cos(a)])  # exact form of (cos(a-pi/2), sin(a-pi/2))

    p_f, _, bump_f = barrier_impact(pos, action[0] * u_forward, params)
    p1, skip_f = map_bounds(pos, p_f, params)
    p_a, _, bump_a = barrier_impact(p1, action[1] * u_aside, params)
    p2, skip_a = map_bounds(p1, p_a, params)

    live = jnp.logical_not(state.done)
    new_pos = jnp.where(live, p2, pos)
    bump_f, bump_a = bump_f & live, bump_a & live
    bumped = bump_f | bump_a
    reached = live & (_depth(new_pos, params) <= params.reach_radius)
    executed = jnp.stack([_norm2(p1 - pos), _norm2(p2 - p1)])
    new_state = EnvState(
        pos=new_pos,
        t=state.t + live.astype(jnp.int32),
        done=state.done | reached,
        bumps=state.bumps + bumped.astype(jnp.int32),
    )
    info = StepInfo(
        bumped=bumped,
        bumped_forward=bump_f,
        bumped_aside=bump_a,
        skipped_forward=skip_f & live,
        skipped_aside=skip_a & live,
        reached=reached,
        executed=jnp.where(live, executed, jnp.zeros_like(executed)),
    )
    return new_state, info


def spike_distances(pos: Array, params: EnvParams) -> Array:
    """``||pos - c_k||_inf`` to every spike centre (float[2] -> float[K]): the general BT distance."""
    return jnp.max(jnp.abs(pos[None, :] - params.spike_centres), axis=-1)


def tactile_distance(pos: Array, params: EnvParams) -> Array:
    """``min_k ||pos - c_k||_inf``, the distance BT compares with ``tactile_range`` (float[2] -> float[]).

    For a straight fence (``params.fence_axis`` = a, the axis along which the K centres are evenly
    spaced; every centre has the same coordinate across it) the minimum over k of
    ``max(|p_across - c_across|, |p_a - c_{k,a}|)`` is ``max(|p_across - c_across|, min_k |p_a - c_{k,a}|)``
    (max is monotone), and the nearest centre along the fence is the rounded index
    ``k* = round((p_a - c_{0,a}) / gap)`` or a neighbour: three distances instead of K, the same
    number bit for bit (every candidate's distance is the one the K-centre minimum takes;
    ``tests/test_env.py`` checks it against :func:`spike_distances` on random positions).
    """
    c = params.spike_centres
    k_count = c.shape[-2]
    if params.fence_axis < 0 or k_count < 2:
        return jnp.min(spike_distances(pos, params))
    a = params.fence_axis
    across = jnp.abs(pos[1 - a] - c[0, 1 - a])
    gap = c[1, a] - c[0, a]
    k = jnp.round((pos[a] - c[0, a]) / gap).astype(jnp.int32)
    cand = jnp.clip(k + jnp.arange(-1, 2), 0, k_count - 1)
    along = jnp.min(jnp.abs(pos[a] - c[cand, a]))
    return jnp.maximum(across, along)


def observe(state: EnvState, params: EnvParams) -> Observation:
    """Observations of the true state (SPEC §1, "Observations"; paper §3.3).

    * ``D = ||target - pos||_2``;
    * ``HA = wrap(atan2(yT - yA, xT - xA) - a)`` in [-pi, pi] (0 when ``D = 0``);
    * ``BT = 1`` iff the barrier is present and ``min_k ||pos - c_k||_inf <= tactile_range``
      ([resolved] min, not max, over the spike centres ``c_k``);
    * ``TVF = 1`` iff ``D <= visual_range`` and ``|HA| <= pi/2``.

    Args:
      state: :class:`EnvState` (``pos`` float[2]).
      params: the world.

    Returns:
      :class:`Observation`: ``depth``/``heading`` float[], ``tactile``/``visual`` int32[].
    """
    pos = jnp.asarray(state.pos)
    delta = params.target - pos
    depth = _norm2(delta)
    heading = wrap_angle(jnp.arctan2(delta[1], delta[0]) - params.orientation)
    tactile = (params.barrier > 0.5) & (tactile_distance(pos, params) <= params.tactile_range)
    visual = (depth <= params.visual_range) & (jnp.abs(heading) <= 0.5 * math.pi)
    return Observation(
        depth=depth,
        heading=heading,
        tactile=tactile.astype(jnp.int32),
        visual=visual.astype(jnp.int32),
    )
