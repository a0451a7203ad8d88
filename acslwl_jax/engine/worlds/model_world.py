"""The model world (``env.kind = model_world``): observations sampled from a known DDN.

The detour environment shows the detection method at work, but its "true" latent structure is not
known in the DDN's own terms. The model world is a ground truth for validity studies
(docs/validity.md): the next observation is *sampled* from a given DDN, the world's ``truth``, for
the action the agent chooses, optionally with an injected binary latent L::

    L_t      ~ Bernoulli(truth.hv[x_t])                      (P(L = 1 | pa(L)_t))
    X'_{t+1} ~ truth.cpts[X][:, x_{t,X}, sf_t, sa_t, L_t]    independently for X in (D, HA, BT, TVF)

i.e. the world is the DDN of SPEC §2 with its HV slot used as L. The truth is built on the paper
prior (with ``world.effect = 0`` world = agent model, and H0 of every surprise test holds
exactly); with ``world.effect > 0`` a latent is injected:

* **L's CPT** ``P(L = 1 | pa) = world.latent_rate`` on the *active cells* of the configured
  parents and 0 elsewhere. A cell is active when every parent lies in its *approach region*
  (:data:`APPROACH_REGION`): ``D in {1, 2}`` (the fence's depth range: the fence at x = 4.5 is
  5.5 from the target, the start 9), ``HA in {4, 5, 6}`` (the target, hence the fence, ahead),
  ``BT = 0`` (approaching, not yet touching: from BT = 0 a touch is the prior's rare outcome),
  ``TVF = 0`` (target not in view). With no parents every cell is active.
* **Children with L = 1** get ``T_X[:, x, a, 1] = (1 - effect) T0_X[:, x, a] + effect e_X(x, a)``
  with ``T0`` the prior and ``e_X(x, a)`` a one-hot column chosen by the *switch* rule
  (:data:`SWITCHES`); every column stays a valid distribution, non-children keep ``T0``:

  - ``"least_likely"`` (default, :func:`least_likely_columns`): all mass on the outcome the
    prior column finds least likely, over all categories (zero-probability ones included), ties
    to the worse utility (larger D', larger |HA' - 5|, BT' = 1, TVF' = 0), then the lowest index.
    Maximally different from the prior: e.g. from D = 2 with SF = 4 the prior says D' in {1, 2}
    and the latent sends D' to 4; from BT = 0 it sends BT' to 1.
  - ``"blocked"`` (detour-inspired, :data:`BLOCKED_OUTCOME`): an invisible obstacle that stops
    progress and is felt: ``D' = D``, ``HA' = HA``, ``BT' = 1``, ``TVF' = 0``.

  For BT both rules give BT' = 1 in every column.
* ``effect = 0`` (or ``latent_rate = 0``, or no children) means no latent: the truth *is* the
  prior (``hv = 0``, both masks False).

:class:`ModelWorld` is a :mod:`world <acslwl_jax.engine.worlds>`: the rollout
(:func:`acslwl_jax.engine.rollout.rollout`) runs the agent in it exactly as in the detour (the same
policy, the same surprise statistics under the agent's own model, the same masking). There are no
positions (``pos = pos_next = 0``) and no bumps; ``action_value`` is drawn inside the chosen
categories as in the detour (for the record only). The episode ends (``reached``) when the sampled
observation has ``D' = 0`` and ``TVF' = 1`` (the target in view at the closest depth); later steps
are masked (``active = False``) and keep the observation unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine.worlds import detour
from acslwl_jax.engine.worlds.protocol import StepInfo
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import detection, spaces, surprise, utility
from acslwl_jax.model import env as env_lib
from acslwl_jax.types import Array
from acslwl_jax.vocab import OBS_CARDS, OBS_NAMES

# Active values of each variable when it is a parent of L (see the module docstring).
APPROACH_REGION = {"D": (1, 2), "HA": (4, 5, 6), "BT": (0,), "TVF": (0,)}
# The "blocked" outcome of each child when L = 1: "same" = keep the value at t, else a category.
BLOCKED_OUTCOME = {"D": "same", "HA": "same", "BT": 1, "TVF": 0}
SWITCHES = ("least_likely", "blocked")  # how the L = 1 child columns are built
DEFAULT_SWITCH = "least_likely"


class WorldParams(NamedTuple):
    """The model world (a pytree; vmappable over a stack of worlds).

    Attributes:
      truth: the world's DDN. Its HV slot is the latent L: ``truth.hv = P(L=1 | x_t)`` (built over
        ``truth.parents``), ``truth.cpts[X][..., 1]`` the L = 1 columns (equal to ``[..., 0]``
        for non-children ``~truth.children``).
      start_x: int32[4], the starting observation (D, HA, BT, TVF): the discretised start of the
        detour environment, (2, 5, 0, 0) for the default geometry.
    """

    truth: ddn_lib.DDN
    start_x: Array  # int32[4]


# --------------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------------


def _mask(names, key: str) -> np.ndarray:
    names = list(names)
    bad = [n for n in names if n not in OBS_NAMES]
    if bad or len(set(names)) != len(names):
        raise ValueError(f"world.{key} must be distinct names among {OBS_NAMES}, got {names}")
    return np.array([n in names for n in OBS_NAMES])


def latent_table(parents, latent_rate: float) -> np.ndarray:
    """``P(L = 1 | x_t)`` over the full joint [5, 11, 2, 2] (float64, host side).

    ``latent_rate`` on the cells whose parent values all lie in :data:`APPROACH_REGION`, 0
    elsewhere; constant along non-parent axes (every cell active with no parents).

    Args:
      parents: bool[4] mask over (D, HA, BT, TVF).
      latent_rate: P(L = 1) in an active cell, in [0, 1].
    Returns:
      float64[5, 11, 2, 2].
    """
    active = np.ones(OBS_CARDS, bool)
    for k, (name, card) in enumerate(zip(OBS_NAMES, OBS_CARDS, strict=True)):
        if parents[k]:
            on = np.isin(np.arange(card), APPROACH_REGION[name])
            shape = [1, 1, 1, 1]
            shape[k] = card
            active &= on.reshape(shape)
    return np.where(active, float(latent_rate), 0.0)


def blocked_columns(k: int) -> np.ndarray:
    """The one-hot "blocked" CPT of variable k, float64[n, n, 5, 11] ([x', x, sf, sa])."""
    n = OBS_CARDS[k]
    target = BLOCKED_OUTCOME[OBS_NAMES[k]]
    rows = np.arange(n) if target == "same" else np.full(n, target)
    col = np.zeros((n, n))
    col[rows, np.arange(n)] = 1.0
    return np.broadcast_to(col[:, :, None, None], (n, n, ddn_lib.N_SF, ddn_lib.N_SA)).copy()


def _badness(k: int) -> np.ndarray:
    """How much outcome x' of variable k lowers the utility (SPEC §2), float64[n]."""
    v = np.arange(OBS_CARDS[k], dtype=np.float64)
    return {"D": v, "HA": np.abs(v - 5.0), "BT": v, "TVF": -v}[OBS_NAMES[k]]


def least_likely_columns(t0: np.ndarray, k: int) -> np.ndarray:
    """One-hot columns on the prior's least likely outcome of every column, float64[n, n, 5, 11].

    For each column ``t0[:, x, sf, sa]`` all mass goes to ``argmin_{x'} t0[x', x, sf, sa]`` over
    all n categories (zero-probability outcomes included); ties go to the outcome with the worse
    utility (larger D', larger |HA' - 5|, BT' = 1, TVF' = 0), then to the lowest index.
    """
    n = OBS_CARDS[k]
    p = np.round(np.asarray(t0, np.float64), 12)  # float noise must not decide ties
    shape = p.shape
    bad = np.broadcast_to(_badness(k)[:, None, None, None], shape)
    index = np.broadcast_to(np.arange(n, dtype=np.float64)[:, None, None, None], shape)
    # np.lexsort: the last key is the primary one (smallest p, then worst, then lowest index).
    idx = np.lexsort((index, -bad, p), axis=0)[0]  # (n, 5, 11)
    return (np.arange(n)[:, None, None, None] == idx[None]).astype(np.float64)


def switched_columns(t0: np.ndarray, k: int, switch: str) -> np.ndarray:
    """The L = 1 target columns of child k: ``"blocked"`` or ``"least_likely"`` (see module doc)."""
    if switch == "blocked":
        return blocked_columns(k)
    if switch == "least_likely":
        return least_likely_columns(t0, k)
    raise ValueError(f"world switch must be one of {SWITCHES}, got {switch!r}")


def make_truth(prior: ddn_lib.DDN, parents, children, effect: float, latent_rate: float,
               switch: str = DEFAULT_SWITCH) -> ddn_lib.DDN:
    """The world's DDN: ``prior`` with the injected latent L (host side; see module docstring).

    Args:
      prior: the DDN the world is built on (its h = 0 slices are used).
      parents, children: bool[4] masks of L over (D, HA, BT, TVF).
      effect: in [0, 1]; the L = 1 child columns are ``(1 - effect) prior + effect blocked``.
      latent_rate: ``P(L = 1)`` in the active parent cells, in [0, 1].
      switch: ``"least_likely"`` (default, :func:`least_likely_columns`) or ``"blocked"``
        (:data:`BLOCKED_OUTCOME`): the one-hot columns mixed in with weight ``effect``.
    Returns:
      a validated ``DDN`` (the prior itself, with hv = 0 and empty masks, when effect = 0 or
      latent_rate = 0).
    """
    effect, latent_rate = float(effect), float(latent_rate)
    if not (0.0 <= effect <= 1.0):
        raise ValueError(f"world.effect must lie in [0, 1], got {effect}")
    if not (0.0 <= latent_rate <= 1.0):
        raise ValueError(f"world.latent_rate must lie in [0, 1], got {latent_rate}")
    parents = np.asarray(parents, bool)
    children = np.asarray(children, bool)
    dtype = prior.hv.dtype
    base = [np.asarray(t, np.float64)[..., 0] for t in prior.cpts]
    if effect == 0.0 or latent_rate == 0.0 or not children.any():
        parents = np.zeros(4, bool)
        children = np.zeros(4, bool)
    cpts = []
    for k, t0 in enumerate(base):
        t1 = (1.0 - effect) * t0 + effect * switched_columns(t0, k, switch) if children[k] else t0
        cpts.append(np.stack([t0, t1], axis=-1))
    hv = latent_table(parents, latent_rate) if children.any() else np.zeros(OBS_CARDS)
    truth = ddn_lib.DDN(
        cpts=tuple(jnp.asarray(t, dtype) for t in cpts), hv=jnp.asarray(hv, dtype),
        parents=jnp.asarray(parents), children=jnp.asarray(children),
    )
    ddn_lib.check_ddn(truth)
    return truth


def start_observation(env_params: env_lib.EnvParams | None = None) -> Array:
    """Discretised start observation of the detour environment, int32[4] ((2, 5, 0, 0) default).

    D bin and HA bin of ``env.start`` against ``env.target``; BT and TVF as observed there
    (0 and 0 for the default geometry).
    """
    env_params = env_lib.EnvParams() if env_params is None else env_params
    x, _ = _detour_reset(jax.random.PRNGKey(0), env_params)
    return jnp.asarray(x, jnp.int32)


# One compiled reset: op by op, the observation's ~40 small operations each compiled on their own
# (about 1.5 s of a fresh process's start-up on 2 cores).
_detour_reset = jax.jit(detour.DETOUR.reset)


def make_world_params(prior: ddn_lib.DDN, parents=("BT", "D"), children=("BT", "D"), effect: float = 0.0,
                      latent_rate: float = 0.5, switch: str = DEFAULT_SWITCH,
                      env_params: env_lib.EnvParams | None = None) -> WorldParams:
    """The model world (host side, before tracing); :func:`acslwl_jax.params.world_params` builds it
    from ``world.*`` and ``agent.p``.

    Args:
      prior: the DDN the world is built on (the paper prior with ``agent.p``).
      parents, children: names of L's parents and children (``world.parents``, ``world.children``).
      effect: how far the L = 1 child columns move to the switched outcome (``world.effect``).
      latent_rate: P(L = 1) in the active parent cells (``world.latent_rate``).
      switch: how the L = 1 columns are built, one of :data:`SWITCHES` (``world.switch``).
      env_params: the detour geometry of the start observation (default ``EnvParams()``).

    Returns:
      :class:`WorldParams`.
    """
    truth = make_truth(prior, _mask(parents, "parents"), _mask(children, "children"), effect, latent_rate,
                       switch)
    return WorldParams(truth=truth, start_x=start_observation(env_params))


def world_from_settings(effect: float, parents=("BT", "D"), children=("BT", "D"),
                        latent_rate: float = 0.5, p: float = 0.2,
                        switch: str = DEFAULT_SWITCH) -> WorldParams:
    """:func:`make_world_params` on the paper prior with ``p`` and the default geometry."""
    return make_world_params(ddn_lib.paper_prior(p), parents, children, effect, latent_rate, switch)


# --------------------------------------------------------------------------------------------
# The world (jit / vmap-able)
# --------------------------------------------------------------------------------------------


def sample_transition(key: Array, truth: ddn_lib.DDN, x: Array, action: Array):
    """One world transition: ``L ~ Bernoulli(truth.hv[x])``, ``X' ~ truth.cpts[X][:, x_X, a, L]``.

    Keys: ``key_latent, key_obs = split(key)``; variable k uses ``fold_in(key_obs, k)``.

    Args:
      key: PRNG key; truth: the world's DDN; x: int32[4]; action: int32[2] (sf, sa).
    Returns:
      ``(x_next int32[4], latent bool)``.
    """
    key_latent, key_obs = jax.random.split(key)
    k_hv = ddn_lib.hv_card(truth)
    if k_hv == 2:
        latent = jax.random.bernoulli(key_latent, ddn_lib.hv_probability(truth, x))
        h = latent.astype(jnp.int32)
    else:  # an HV of cardinality K > 2 (em.hv_card): L ~ Categorical(P(L = . | x)), latent = L != 0
        weights = jnp.stack(ddn_lib.hv_weights(ddn_lib.hv_probability(truth, x), k_hv))
        h = jax.random.categorical(key_latent, jnp.log(jnp.maximum(weights, 0.0))).astype(jnp.int32)
        latent = h > 0
    x_next = []
    for k, t in enumerate(truth.cpts):
        col = t[:, x[k], action[0], action[1], h]
        logits = jnp.where(col > 0, jnp.log(jnp.where(col > 0, col, 1.0)), -jnp.inf)
        x_next.append(jax.random.categorical(jax.random.fold_in(key_obs, k), logits))
    return jnp.stack(x_next).astype(jnp.int32), latent


@dataclasses.dataclass(frozen=True)
class ModelWorld:
    """The model world as a :mod:`world <acslwl_jax.engine.worlds>`; ``params`` is :class:`WorldParams`,
    ``state`` a :class:`WorldState`. ``episodic=False`` never ends an episode (every step active: a
    fixed number of steps, for checks of the pooled statistic that must not depend on a stopping rule).

    A step (keys ``key_act, key_world = split(key)``) draws the continuous action inside the chosen
    categories (``spaces.action_to_continuous``, for the record only), samples L_t and x_{t+1} from
    ``params.truth`` (:func:`sample_transition`) and ends the episode at ``D' = 0`` and ``TVF' = 1``;
    after the end x stays and L is False.
    """

    episodic: bool = True

    def reset(self, key: Array, params: WorldParams) -> tuple[Array, WorldState]:
        """``(start_x, state)``: the episode starts at ``params.start_x``."""
        del key
        x0 = jnp.asarray(params.start_x, jnp.int32)
        return x0, WorldState(x0, jnp.zeros((), bool))

    def step(self, key: Array, state: WorldState, action: Array, params: WorldParams):
        """``(x_next int32[4], state, StepInfo)``; a no-op once the episode ended."""
        key_act, key_world = jax.random.split(key)
        active = jnp.logical_not(state.done)
        value = spaces.action_to_continuous(key_act, action)
        sampled, latent = sample_transition(key_world, params.truth, state.x, action)
        x_next = jnp.where(active, sampled, state.x)
        reached = active & (x_next[0] == 0) & (x_next[3] == 1) & self.episodic
        done = state.done | reached
        info = StepInfo(done=done, bumped=jnp.zeros((), bool), action_value=value, latent=latent & active)
        return x_next, WorldState(x_next, done), info

    def position(self, state: WorldState) -> Array:
        """No positions in the model world: float[2] zeros."""
        return jnp.zeros((2,), jnp.result_type(float))


class WorldState(NamedTuple):
    """What changes every step in the model world."""

    x: Array  # int32[4]: the current observation
    done: Array  # bool: the episode has ended


# --------------------------------------------------------------------------------------------
# Accuracy of a learned model against the truth (jit / vmap-able)
# --------------------------------------------------------------------------------------------


def visited_columns(x: Array, action: Array, valid: Array) -> tuple:
    """Which CPT columns the data visited: bool[n_X, 5, 11] per variable, ``(x_{t,X}, sf, sa)``.

    Args:
      x: int32[T, 4]; action: int32[T, 2]; valid: bool[T] (e.g. ``Trace.active``).
    """
    out = []
    for k, n in enumerate(OBS_CARDS):
        idx = (x[:, k], action[:, 0], action[:, 1])
        out.append(jnp.zeros((n, ddn_lib.N_SF, ddn_lib.N_SA), bool).at[idx].max(valid))
    return tuple(out)


def child_cpt_error(model: ddn_lib.DDN, truth: ddn_lib.DDN, children, x: Array, action: Array,
                    valid: Array, h: int = 1) -> Array:
    """Mean absolute difference of the children's h-slices over the visited columns.

    ``sum_{c child} sum_{visited (x, a)} sum_{x'} |model.cpts[c][x', x, a, h] - truth.cpts[c][x', x,
    a, 1]| / (number of entries summed)``: every entry of every visited child column counts once
    (the truth's L = 1 slice is the reference). 0 when nothing was visited.

    Args:
      model: the learned DDN (or the prior, for the baseline); truth: the world's DDN.
      children: bool[4], the children whose CPTs are compared.
      x, action, valid: the data (``Trace.x``, ``Trace.action``, ``Trace.active``).
      h: the slice of ``model`` compared (1: the learned HV = 1 columns; 0: the prior's).
    Returns:
      float scalar.
    """
    children = jnp.asarray(children, bool)
    visited = visited_columns(x, action, valid)
    total = jnp.zeros((), model.hv.dtype)
    count = jnp.zeros((), model.hv.dtype)
    for c in range(4):
        diff = jnp.abs(model.cpts[c][..., h] - truth.cpts[c][..., 1])  # (n, n, 5, 11)
        w = (visited[c] & children[c]).astype(diff.dtype)[None]  # (1, n, 5, 11)
        total = total + jnp.sum(diff * w)
        count = count + jnp.sum(w) * OBS_CARDS[c]
    return total / jnp.maximum(count, 1.0)


# --------------------------------------------------------------------------------------------
# Exact levels of the tests at one step (jit / vmap-able)
# --------------------------------------------------------------------------------------------


def exact_rejection_probability(model: ddn_lib.DDN, x: Array, action: Array, alpha,
                                p_floor=1e-12, v_floor=1e-12) -> Array:
    """Exact probability that the per-step test of each variable rejects, when x' ~ the model.

    ``sum_j P(X' = j | x, a) 1[C_S(j || P(X' | x, a)) >= z_{1-alpha/2}]`` by enumerating the
    outcomes of each variable (SPEC §3): the realised level of the single-step test at (x, a).

    Args:
      model: the DDN that both predicts and generates; x: int32[4]; action: int32[2];
      alpha: test level; p_floor, v_floor: the numerical floors.
    Returns:
      float[4] over (D, HA, BT, TVF).
    """
    out = []
    for p in ddn_lib.predictive(model, x, action):
        cs = surprise.surprise_coefficient(jnp.broadcast_to(p, (p.shape[0],) + p.shape),
                                           jnp.arange(p.shape[0]), p_floor, v_floor)
        out.append(jnp.sum(jnp.where(surprise.reject(cs, alpha), p, 0.0)))
    return jnp.stack(out)


def exact_latent_probability(model: ddn_lib.DDN, x: Array, action: Array, meu, threshold,
                             p_floor=1e-12, v_floor=1e-12, w: utility.Utility = utility.PAPER_UTILITY) -> Array:
    """Exact probability of a latent event (SPEC §4) at (x, a) when x' ~ the model.

    ``sum_g P_U(g) 1[C_U(g) < 0 and IP_HV(C_U(g)) >= threshold]`` over the utility values g.

    Args:
      model: the DDN; x: int32[4]; action: int32[2]; meu: MEU(t) of the action;
      threshold: the IP_HV threshold; p_floor, v_floor: floors; w: the utility weights (static).
    Returns:
      float scalar.
    """
    p_u = utility.utility_distribution(ddn_lib.predictive_joint(model, x, action), w)  # (G,)
    g = p_u.shape[0]
    values = utility.utility_values(action, w)  # (G,)
    c_u = surprise.utility_surprise(jnp.broadcast_to(p_u, (g, g)), jnp.arange(g), values, meu,
                                    p_floor, v_floor)
    event = detection.latent_events(c_u, surprise.influence_probability(c_u), True, threshold)
    return jnp.sum(jnp.where(event, p_u, 0.0))
