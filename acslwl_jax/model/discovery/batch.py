"""One agent's phase 1 as one jit-able function, and the batch: random interaction (:func:`collect`),
the structure and CPTs of one seed (:func:`analyse`, :func:`discover_seed`), a batch of seeds
(:func:`discover_batch`), the learned CPTs as a DDN (:func:`to_ddn`) and the phase-1 keys.
The host loop over seed chunks is :mod:`acslwl_jax.engine.phase1`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces
from acslwl_jax.model.discovery.estimators import H_BASE_EPS, entropy_from_counts, joint_counts
from acslwl_jax.model.discovery.selection import (
    estimate_cpt,
    forward_select,
    subset_conditional_entropies,
)
from acslwl_jax.model.discovery.tests import Intratemporal, intratemporal_graph
from acslwl_jax.vocab import ACTION_NAMES, OBS_CARDS, OBS_NAMES

Array = jax.Array

#: Sources of an intertemporal edge, the columns of every parent mask: actions, then Obs_t.
CANDIDATE_NAMES = ACTION_NAMES + OBS_NAMES  # ("SF", "SA", "D", "HA", "BT", "TVF")
#: ``fold_in`` index of the phase-1 key under a seed's key (phase-2 epochs use 0..max_epochs-1).
PHASE1_FOLD = 2**20


# --------------------------------------------------------------------------------------------
# 1. Random interaction
# --------------------------------------------------------------------------------------------


class Samples(NamedTuple):
    """Transitions of one agent's random interaction (add a leading seed axis under vmap)."""

    x: Array  # int32[steps, 4]  discrete observation (D, HA, BT, TVF) at t
    action: Array  # int32[steps, 2]  action categories (SF, SA) at t
    x_next: Array  # int32[steps, 4]  discrete observation at t+1
    valid: Array  # bool[steps]  the transition comes from a live (not done) state


def collect(key: Array, env_params: env_lib.EnvParams, steps: int, t_max: int) -> Samples:
    """Random interaction with the environment (paper §5, phase 1.a).

    Every step draws ``sf ~ U{0..4}``, ``sa ~ U{0..10}`` independently and uniformly, sends the
    continuous value drawn uniformly inside the categories (``spaces.action_to_continuous``) to
    ``env.step`` and records ``(x_t, (sf, sa), x_{t+1})`` discretised by
    ``spaces.discretize_observation``. An episode restarts at the start state after the step that
    reaches the target or that is its ``t_max``-th. One ``lax.scan`` over ``steps``.

    Args:
      key: PRNG key of this agent's phase 1.
      env_params: the world (phase 1 uses it without the fence, see :meth:`Static.env_params`).
      steps: number of transitions (static).
      t_max: episode length limit (static), ``>= 1``.

    Returns:
      :class:`Samples` with ``x``, ``x_next`` int32[steps, 4], ``action`` int32[steps, 2],
      ``valid`` bool[steps] (always True here: a finished episode restarts at once).
    """
    key_reset, key_sf, key_sa, key_cont, key_env = jax.random.split(key, 5)
    sf = jax.random.randint(key_sf, (steps,), 0, spaces.N_SF, dtype=jnp.int32)
    sa = jax.random.randint(key_sa, (steps,), 0, spaces.N_SA, dtype=jnp.int32)
    action = jnp.stack([sf, sa], axis=-1)  # (steps, 2)
    cont = spaces.action_to_continuous(key_cont, action)  # (steps, 2)
    env_keys = jax.random.split(key_env, steps)

    state0 = env_lib.reset(key_reset, env_params)
    x0 = spaces.discretize_observation(env_lib.observe(state0, env_params), env_params)

    def body(carry, inputs):
        state, x = carry
        k, u = inputs
        new_state, _ = env_lib.step(k, state, u, env_params)
        x_next = spaces.discretize_observation(env_lib.observe(new_state, env_params), env_params)
        restart = new_state.done | (new_state.t >= t_max)
        after = jax.tree.map(lambda s0, s: jnp.where(restart, s0, s), state0, new_state)
        x_after = jnp.where(restart, x0, x_next)
        return (after, x_after), (x, x_next, jnp.logical_not(state.done))

    _, (xs, x_nexts, valid) = jax.lax.scan(body, (state0, x0), (env_keys, cont))
    return Samples(x=xs, action=action, x_next=x_nexts, valid=valid)


# --------------------------------------------------------------------------------------------
# One seed
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Static:
    """What sets a shape or selects code in phase 1 (hashable; fixed before tracing).

    The barrier-free world is static too (``env``, a tuple of ``make_env_params`` keyword
    arguments): compiled as constants, the inactive BarrierImpact folds away, which made the
    interaction several times faster on CPU than with the world as a traced argument.
    """

    steps: int  # phase1.steps
    t_max: int  # experiment.t_max
    estimator: str  # phase1.estimator
    parents: str = "discovered"  # phase1.parents: discovered | paper | union (see _intertemporal)
    env: tuple = ()  # ((name, value), ...) keyword arguments of env.make_env_params

    def env_params(self) -> env_lib.EnvParams:
        """The world of this config, always without the fence (phase 1 is barrier-free)."""
        return env_lib.make_env_params(**{**dict(self.env), "barrier": False})


class Hyper(NamedTuple):
    """Numeric phase-1 parameters (a pytree of scalars)."""

    alpha_dep: Array  # float[]  phase1.alpha_dep
    alpha_c: Array  # float[]  phase1.alpha_c
    min_gain: Array  # float[]  phase1.min_gain
    prior_count: Array  # float[]  phase1.prior_count


class SeedDiscovery(NamedTuple):
    """What phase 1 learns for one seed (a leading seed axis when batched)."""

    cpts: tuple  # 4 x float[|X|, |X|, 5, 11]  T_X[x', x, sf, sa] (D, HA, BT, TVF)
    col_counts: tuple  # 4 x float[|X|, 5, 11]  n(x, sf, sa) of the data (visited columns)
    intra: Intratemporal  # G_0 tests: [4] and [6]
    parents: Array  # bool[4, 6]  parents of X_{t+1} over CANDIDATE_NAMES (own X_t always True)
    gain: Array  # float[4, 6]  partial NormT gain at selection (own X_t: I(X';X)/H(X'))
    rank: Array  # int32[4, 6]  order of selection; own X_t = 0; not selected = -1
    h_next: Array  # float[4]  H(X_{t+1})
    h_base: Array  # float[4]  H(X_{t+1} | X_t)
    norm_t: Array  # float[4]  NormT of the selected set
    n_valid: Array  # float[]  number of valid transitions


PARENT_MODES = ("discovered", "paper", "union")


def _intertemporal(samples: Samples, hyper: Hyper, estimator: str, parents: str = "discovered"):
    """Forward selection and CPT of every X_{t+1} from one dense joint table per target."""
    # phase1.parents: ``discovered`` keeps the forward selection's parents; ``paper`` uses the paper's
    # initial-DDN parents of every X_{t+1} (SF, SA and its own X_t) instead; ``union`` adds those to
    # the discovered ones (an added parent has rank 0 and gain 0, like the own X_t). Without the
    # fence phase 1 never sees BT = 1, so discovery gives BT' no action parent; ``union`` does.
    if parents not in PARENT_MODES:
        raise ValueError(f"phase1.parents must be one of {PARENT_MODES}, got {parents!r}")
    w = samples.valid.astype(jnp.result_type(float))
    x, a, xn = samples.x, samples.action, samples.x_next
    parent_cols = [(x[:, i], OBS_CARDS[i]) for i in range(4)]
    parent_cols += [(a[:, 0], spaces.N_SF), (a[:, 1], spaces.N_SA)]
    # Table axes: 0 = X_{t+1}, 1..4 = D, HA, BT, TVF at t, 5 = SF, 6 = SA.
    axis_of = {"SF": 5, "SA": 6, "D": 1, "HA": 2, "BT": 3, "TVF": 4}
    out = {k: [] for k in ("cpts", "col", "parents", "gain", "rank", "h_next", "h_base", "norm_t")}
    for j, name in enumerate(OBS_NAMES):
        counts = joint_counts([(xn[:, j], OBS_CARDS[j])] + parent_cols, w)
        cands = [c for c in CANDIDATE_NAMES if c != name]  # 5 candidates
        hc = subset_conditional_entropies(counts, 0, (axis_of[name],),
                                          tuple(axis_of[c] for c in cands))
        sel = forward_select(hc, hyper.min_gain)
        h_next = entropy_from_counts(counts, (0,))
        own = jnp.where(h_next > H_BASE_EPS, (h_next - sel.h_base) / jnp.where(
            h_next > H_BASE_EPS, h_next, 1.0), 0.0)
        idx = {c: k for k, c in enumerate(cands)}
        mask = jnp.stack([jnp.array(True) if c == name else sel.mask[idx[c]]
                          for c in CANDIDATE_NAMES])
        gain = jnp.stack([own if c == name else sel.gain[idx[c]] for c in CANDIDATE_NAMES])
        rank = jnp.stack([jnp.array(0, jnp.int32) if c == name else sel.rank[idx[c]]
                          for c in CANDIDATE_NAMES])
        paper = jnp.asarray([c in ACTION_NAMES or c == name for c in CANDIDATE_NAMES])
        if parents != "discovered":
            added = paper & ~mask
            mask = (mask | paper) if parents == "union" else paper
            gain = jnp.where(added, 0.0, gain)
            rank = jnp.where(added, 0, rank)
        rank = jnp.where(mask, rank, -1)
        use_sf, use_sa = mask[CANDIDATE_NAMES.index("SF")], mask[CANDIDATE_NAMES.index("SA")]
        others = tuple(axis_of[o] for o in OBS_NAMES if o != name)
        reduced = jnp.sum(counts, axis=others)  # (|X'|, |X|, 5, 11)
        cpt = estimate_cpt(reduced, use_sf, use_sa, estimator,
                           hyper.prior_count)
        out["cpts"].append(cpt)
        out["col"].append(jnp.sum(reduced, axis=0))
        out["parents"].append(mask)
        out["gain"].append(gain)
        out["rank"].append(rank)
        out["h_next"].append(h_next)
        out["h_base"].append(sel.h_base)
        out["norm_t"].append(sel.norm_t)
    return out


def analyse(samples: Samples, hyper: Hyper, static: Static) -> SeedDiscovery:
    """Structure and CPTs of one agent from its transitions (phase 1.b and 1.c).

    Args:
      samples: :class:`Samples` of one agent (no seed axis).
      hyper: :class:`Hyper` numeric parameters.
      static: :class:`Static` (only ``estimator`` is used here).

    Returns:
      :class:`SeedDiscovery`.
    """
    intra = intratemporal_graph(samples.x, samples.valid, hyper.alpha_dep, hyper.alpha_c)
    inter = _intertemporal(samples, hyper, static.estimator, static.parents)
    return SeedDiscovery(
        cpts=tuple(inter["cpts"]),
        col_counts=tuple(inter["col"]),
        intra=intra,
        parents=jnp.stack(inter["parents"]),
        gain=jnp.stack(inter["gain"]),
        rank=jnp.stack(inter["rank"]),
        h_next=jnp.stack(inter["h_next"]),
        h_base=jnp.stack(inter["h_base"]),
        norm_t=jnp.stack(inter["norm_t"]),
        n_valid=jnp.sum(samples.valid.astype(jnp.result_type(float))),
    )


def discover_seed(key: Array, env_params: env_lib.EnvParams, hyper: Hyper, static: Static
                  ) -> SeedDiscovery:
    """Phase 1 of one agent: random interaction (:func:`collect`), then :func:`analyse`.

    Args:
      key: the phase-1 PRNG key of the seed (:func:`phase1_keys`).
      env_params: the barrier-free world (:meth:`Static.env_params`).
      hyper: :class:`Hyper` numeric parameters.
      static: :class:`Static` (steps, t_max, estimator).

    Returns:
      :class:`SeedDiscovery`.
    """
    return analyse(collect(key, env_params, static.steps, static.t_max), hyper, static)


def discover_batch(keys: Array, hyper: Hyper, static: Static) -> SeedDiscovery:
    """:func:`discover_seed` for a batch of seeds in the world ``static.env_params()``.

    Two jitted calls (cached per static config and batch shape): the interaction, ``vmap``-ped
    over seeds (the scan's per-step cost is shared), then the statistics, seed after seed with
    ``lax.map``, because one seed's count tables (up to ~0.5 M cells) stay in cache while a
    vmapped batch of them does not. Each seed's result depends only on its key.

    Args:
      keys: key[n] phase-1 keys.
      hyper: :class:`Hyper`.
      static: :class:`Static` (shapes, estimator and the world, compiled as constants).

    Returns:
      :class:`SeedDiscovery` with a leading axis n.
    """
    collect_fn, analyse_fn = _batched(static)
    return analyse_fn(collect_fn(keys), hyper)


@functools.lru_cache(maxsize=8)
def _batched(static: Static):
    """The two jitted halves of :func:`discover_batch` for one static config."""
    env_params = static.env_params()
    collect_fn = jax.jit(jax.vmap(lambda key: collect(key, env_params, static.steps,
                                                      static.t_max)))
    analyse_fn = jax.jit(lambda samples, hyper: jax.lax.map(
        lambda smp: analyse(smp, hyper, static), samples))
    return collect_fn, analyse_fn


def to_ddn(cpts) -> ddn_lib.DDN:
    """A DDN (SPEC §2 layout) from phase-1 CPTs ``T[x', x, sf, sa]`` (any leading batch axes).

    The HV slice h = 1 is a copy of h = 0, ``hv`` is all zeros and both masks are False: the
    learned model has no hidden variable.

    Args:
      cpts: 4 arrays float[..., |X|, |X|, 5, 11] (D, HA, BT, TVF).

    Returns:
      :class:`acslwl_jax.model.ddn.DDN` with cpts float[..., |X|, |X|, 5, 11, 2],
      hv float[..., 5, 11, 2, 2], masks bool[..., 4].
    """
    cpts = tuple(jnp.asarray(t) for t in cpts)
    batch = cpts[0].shape[:-4]
    dtype = cpts[0].dtype
    return ddn_lib.DDN(
        cpts=tuple(jnp.repeat(t[..., None], ddn_lib.N_HV, axis=-1) for t in cpts),
        hv=jnp.zeros(batch + ddn_lib.HV_SHAPE, dtype),
        parents=jnp.zeros(batch + (4,), bool),
        children=jnp.zeros(batch + (4,), bool),
    )


# --------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------


def phase1_keys(root_seed: int, start: int, stop: int) -> Array:
    """Phase-1 keys of seeds [start, stop): ``fold_in(fold_in(PRNGKey(seed), i), 2**20)``. key[n].

    Seed i's key ``fold_in(PRNGKey(seed), i)`` is the one phase 2 folds epochs 0, 1, ... into;
    phase 1 folds in ``PHASE1_FOLD = 2**20`` so its stream never meets an epoch's.
    """
    root = jax.random.PRNGKey(root_seed)
    idx = jnp.arange(start, stop, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(root, i), PHASE1_FOLD))(idx)
