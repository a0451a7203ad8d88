"""One epoch of one agent in any world: a ``lax.scan`` over ``t_max`` steps (SPEC §6.2, paper §5 phase 2 (a)).

Each step: the evidence x_t (the observation the world returned last), the MEU action a* (eq:MEU),
one step of the world (:mod:`acslwl_jax.engine.worlds`: it draws the continuous action inside the
categories and returns x_{t+1}), and the surprises of the outcome against the prediction made
before acting: per observation variable the surprise coefficient C_S and the signed standardised
information s (eq:surprise_coefficient, eq:hypothesis test), and for the utility C_U
(eq:Utility_surprise) and the probability of influence IP_HV (eq:probability_influence_HV). Steps
after the episode ended (the world's ``done``) are masked (``active = False``) and leave the state
unchanged.

The model is fixed during an epoch, so the decision and every surprise of an outcome are entries
of the agent's tables (:class:`~acslwl_jax.model.tables.AgentTables`, built once per fit). The scan
(:func:`record`) therefore keeps only what the world did: the visited states (one byte a step), the
number of executed steps and two counts, and, for traced seeds, the positions; the per-step
surprises are gathered from the tables afterwards (:func:`expand`), for every step at once. The
per-transition definitions (:func:`step_surprises`) are the reference the tables are tested
against (``tests/test_tables.py``).

The functions are of ONE seed; batches are ``jax.vmap`` over seed keys (:mod:`acslwl_jax.engine.batching`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.engine.worlds import World
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import detection, surprise, utility
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import tables as tables_lib
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_STATES


class RolloutParams(NamedTuple):
    """Numeric parameters of a rollout (a pytree; can be vmapped over for grids).

    ``utility`` is static data (a registered static node: no leaves, its value selects the compiled
    function). ``critical`` is None (the per-step test rejects at ``C_S >= z_{1-alpha/2}``) or the
    calibrated per-variable critical values (``surprise.calibration=model_world``).
    """

    env: env_lib.EnvParams
    p_floor: Array  # float scalar, SPEC §3
    v_floor: Array  # float scalar
    alpha: Array  # float scalar, level of the observation test
    detect_threshold: Array  # float scalar, IP_HV threshold of a latent event (SPEC §4)
    utility: utility.Utility = utility.PAPER_UTILITY  # static: the utility weights (SPEC §2)
    critical: Array | None = None  # float[4]: per-variable critical values of C_S, or None
    pooled_critical: Array | None = None  # float[4]: critical values of |Z_X| (pooled test), or None
    # float scalar: a latent event is C_U <= -cu_critical (calibrated; the same rule as IP_HV >=
    # Phi(cu_critical), without float32 saturation of IP_HV near 1), or None: IP_HV >= detect_threshold
    cu_critical: Array | None = None


def make_rollout_params(env_params, p_floor=1e-12, v_floor=1e-12, alpha=0.05,
                        detect_threshold=None, utility_weights=None, critical=None,
                        pooled_critical=None, cu_critical=None) -> RolloutParams:
    """Bundle rollout parameters; ``detect_threshold=None`` means ``1 - alpha/2`` (SPEC §4).

    ``utility_weights`` (default the paper's) is a :class:`~acslwl_jax.model.utility.Utility`;
    ``critical`` / ``pooled_critical``: optional float[4] critical values of the per-step test's
    C_S and of the pooled test's |Z_X|, ``cu_critical`` the latent-event threshold on ``-C_U``
    (``surprise.calibration=model_world``).
    """
    thr = 1.0 - alpha / 2.0 if detect_threshold is None else detect_threshold
    f = jnp.asarray
    w = utility.PAPER_UTILITY if utility_weights is None else utility_weights
    crit = None if critical is None else f(critical, float)
    pcrit = None if pooled_critical is None else f(pooled_critical, float)
    cu = None if cu_critical is None else f(cu_critical, float)
    return RolloutParams(env_params, f(p_floor, float), f(v_floor, float), f(alpha, float), f(thr, float),
                         w, crit, pcrit, cu)


class Trace(NamedTuple):
    """Per-step record of one epoch; leading axis t_max (plus a seed axis when vmapped)."""

    pos: Array  # float[T, 2]   agent centre before the step
    pos_next: Array  # float[T, 2]   agent centre after the step
    x: Array  # int32[T, 4]   observation categories at t (D, HA, BT, TVF)
    x_next: Array  # int32[T, 4]   observation categories at t+1
    action: Array  # int32[T, 2]   chosen categories (SF, SA)
    action_value: Array  # float[T, 2]   continuous values sent to the environment
    bumped: Array  # bool[T]       BarrierImpact activated
    utility: Array  # float[T]      realised utility U(x_{t+1}, a_t)
    meu: Array  # float[T]      MEU(t)
    c_u: Array  # float[T]      utility surprise coefficient C_U
    ip_hv: Array  # float[T]      IP_HV = P(HV=1 | C_U)
    hv_prob: Array  # float[T]      the model's P(HV != 0 | x_t), P(HV=1 | x_t) if binary (0 without HV)
    c_s: Array  # float[T, 4]   C_S of each observation variable
    s: Array  # float[T, 4]   signed standardised information of each variable
    p_value: Array  # float[T, 4]   p-value of the per-step test
    reject: Array  # bool[T, 4]    per-step test rejects H0 at alpha
    latent: Array  # bool[T]       latent event: C_U < 0 and IP_HV >= threshold (SPEC §4)
    p_obs: Array  # float[T, 4]   model probability of each observed x'_X before any floor (0: impossible)
    p_u_obs: Array  # float[T]      P_U of the observed utility value before any floor
    active: Array  # bool[T]       step executed before the episode ended
    reached: Array  # bool[T]       target reached at the end of this step
    world_latent: Array  # bool[T]  the world's true latent L at active steps (model world; False in the detour)


class StepSurprises(NamedTuple):
    """The surprise statistics of one observed transition (SPEC §3-4); a pytree of per-step arrays."""

    utility: Array  # float[]    U(x_{t+1}, a_t)
    c_u: Array  # float[]        utility surprise C_U (eq:Utility_surprise)
    ip_hv: Array  # float[]      IP_HV = Phi(-C_U) (eq:probability_influence_HV)
    c_s: Array  # float[4]       C_S = |s| per observation variable (eq:surprise_coefficient)
    s: Array  # float[4]         signed standardised information per variable
    p_value: Array  # float[4]   two-sided p-value of the per-step test
    reject: Array  # bool[4]     the per-step test rejects at alpha
    latent: Array  # bool[]      latent event: C_U < 0 and IP_HV >= threshold (SPEC §4)
    p_obs: Array  # float[4]     model probability of each observed x'_X before any floor (SPEC §7)
    p_u_obs: Array  # float[]    P_U of the observed utility value before any floor


def step_surprises(model: ddn_lib.DDN, x: Array, action: Array, x_next: Array,
                   meu: Array, params: RolloutParams) -> StepSurprises:
    """Surprise statistics of an observed transition under the model's prediction.

    Args:
      model: the agent's DDN.
      x: int32[4] observation at t; action: int32[2] chosen (sf, sa); x_next: int32[4] at t+1.
      meu: float scalar, MEU(t) of the chosen action.
      params: floors, alpha and threshold.

    Returns:
      :class:`StepSurprises` (utility, c_u, ip_hv, c_s float[4], s float[4], p_value float[4],
      reject bool[4], latent bool, p_obs float[4]: the unfloored probability of each observed x'_X,
      p_u_obs: the unfloored P_U of the observed utility value).
    """
    return step_surprises_from_tables(ddn_lib.step_tables(model, params.utility), x, action, x_next, meu, params)


def step_surprises_from_tables(tables: ddn_lib.StepTables, x, action, x_next, meu, params) -> StepSurprises:
    """:func:`step_surprises` from the epoch's precomputed :class:`~acslwl_jax.model.ddn.StepTables`.

    Per variable X: ``C_S(x'_X || P(X' | x_t, a))`` and the signed information ``s`` under the
    HV-marginalised predictive marginal (eq:surprise_coefficient, eq:hypothesis test). Utility:
    ``P_U = sum_h P(h | x_t) P_U(. | h)`` with ``P_U(. | h)`` the utility distribution of the
    product of the per-h columns (the predictive joint is a mixture of two products), then
    ``C_U`` (eq:Utility_surprise) and ``IP_HV`` (eq:probability_influence_HV).
    """
    pf, vf, w = params.p_floor, params.v_floor, params.utility
    cols, ph = ddn_lib.predictive_by_hv_from_tables(tables, x, action)  # 4 x [K (h), n_X]
    marginals = [ddn_lib.mix([c[h] for h in range(c.shape[0])], ph) for c in cols]
    s = jnp.stack([surprise.signed_information(m, x_next[i], pf, vf) for i, m in enumerate(marginals)])
    c_s = jnp.abs(s)  # C_S = |s| (eq:surprise_coefficient), computed once
    p_u_h = utility.utility_distribution_factorised(*cols, w=w)  # [K (h), G]
    p_u = ddn_lib.mix([p_u_h[h] for h in range(p_u_h.shape[0])], ph)
    u = utility.utility(x_next, action, w)
    group = utility.utility_group(x_next, w)
    c_u = surprise.utility_surprise(p_u, group, u, meu, pf, vf)
    # Unfloored probabilities of what was observed: the floor-invariant statistics (SPEC §7)
    # count p = 0 outcomes apart and take medians over the others.
    p_obs = jnp.stack([m[x_next[i]] for i, m in enumerate(marginals)])
    ip = surprise.influence_probability(c_u)
    # Calibrated critical values replace z_{1-alpha/2} (static choice: None or an array).
    reject = surprise.reject(c_s, params.alpha) if params.critical is None else c_s >= params.critical
    return StepSurprises(
        utility=u, c_u=c_u, ip_hv=ip, c_s=c_s, s=s,
        p_value=surprise.p_value(c_s), reject=reject,
        latent=(detection.latent_events(c_u, ip, True, params.detect_threshold) if params.cu_critical is None
                else (c_u < 0) & (c_u <= -params.cu_critical)),
        p_obs=p_obs, p_u_obs=p_u[group],
    )


class Path(NamedTuple):
    """The world's side of each step, kept for traced seeds only (``record(..., full=True)``)."""

    pos: Array  # float[T, 2]   agent centre before the step
    pos_next: Array  # float[T, 2]   agent centre after the step
    action_value: Array  # float[T, 2]   continuous values sent to the world
    bumped: Array  # bool[T]       a restrictor shortened the move (at an executed step)
    world_latent: Array  # bool[T]  the world's true latent at an executed step


class Record(NamedTuple):
    """What the scan of one epoch keeps (:func:`record`); everything else follows from it and the tables."""

    states: Array  # uint8[T + 1]: flat index (tables.state_index) of x_0 .. x_T (x_{t+1} = x_t after the end)
    n_active: Array  # int32: executed steps (steps t < n_active ran before the episode ended)
    done: Array  # bool: the episode ended within the epoch (target reached)
    bumps: Array  # int32: executed steps with a bump
    fence_steps: Array  # int32: executed steps starting left of the fence (position x < fence_x)
    path: Path | None  # per-step positions, action values, bumps, true latent (full=True), else None


def agent_of(model: ddn_lib.DDN, params: RolloutParams, policy: ddn_lib.Policy | None = None) -> tables_lib.AgentTables:
    """The :class:`~acslwl_jax.model.tables.AgentTables` of a model under the rollout's utility and floors,
    for ``policy`` (e.g. a planned one, ``agent.horizon > 1``; None: the MEU policy ``ddn.policy_of``)."""
    policy = ddn_lib.policy_of(model, params.utility) if policy is None else policy
    return tables_lib.agent_tables(model, policy, params.p_floor, params.v_floor, params.utility)


class Walk(NamedTuple):
    """The scan state of a rollout between steps (:func:`walk`)."""

    xi: Array  # int32: flat index of the current observation x_t
    state: object  # the world's state
    n_active: Array  # int32: executed steps so far
    bumps: Array  # int32: executed steps with a bump so far
    fence: Array  # int32: executed steps starting left of the fence so far


def start(key: Array, world: World, world_params) -> Walk:
    """The :class:`Walk` before step 0: the world's reset with key ``key``."""
    x0, state0 = world.reset(key, world_params)
    zero = jnp.zeros((), jnp.int32)
    return Walk(tables_lib.state_index(x0), state0, zero, zero, zero)


def walk(key: Array, world: World, world_params, actions: Array, steps: Array, init: Walk, fence_x=0.0,
         full: bool = False, t_max: int | None = None):
    """Steps ``steps`` (int32[K], the global step indices t) of one agent from ``init``.

    Step t: the action of x_t (``actions``, int32[220, 2], the policy of the agent's tables), the
    world's step with key ``fold_in(key, t)``, the index of x_{t+1}. With ``t_max`` (static), a step
    t >= t_max is a no-op (the walk stays as it was; a padded last segment of :func:`record`'s
    segmented callers).

    Returns:
      ``(walk, out)``: the :class:`Walk` after the steps and per step the uint8 index of x_{t+1}
      (with ``full``, also its :class:`Path` entry).
    """

    def body(carry: Walk, t):
        active = jnp.logical_not(carry.state.done)
        pos = world.position(carry.state)
        x_next, new_state, info = world.step(jax.random.fold_in(key, t), carry.state, actions[carry.xi], world_params)
        xi_next = tables_lib.state_index(x_next)
        bumped = info.bumped & active
        count = lambda flag: flag.astype(jnp.int32)  # noqa: E731
        new = Walk(xi_next, new_state, carry.n_active + count(active), carry.bumps + count(bumped),
                   carry.fence + count(active & (pos[0] < fence_x)))
        if t_max is not None:  # a padded step: nothing happens
            new = jax.tree.map(lambda a, b: jnp.where(t < t_max, a, b), new, carry)
        out = new.xi.astype(jnp.uint8)
        if full:
            out = (out, Path(pos, world.position(new.state), info.action_value, bumped, info.latent & active))
        return new, out

    return jax.lax.scan(body, init, steps)


def record(key: Array, world: World, world_params, agent: tables_lib.AgentTables, t_max: int,
           fence_x=0.0, full: bool = False) -> Record:
    """Run one epoch of one agent in ``world`` and keep its :class:`Record`.

    Step t (key ``fold_in(key, t)`` for the world): the action of x_t from the agent's policy, the
    world's step, the index of x_{t+1} (:func:`walk`).

    Args:
      key: PRNG key of this (seed, epoch).
      world: a :class:`~acslwl_jax.engine.worlds.World` (static); world_params: its parameters.
      agent: the agent's tables (only its policy is read here).
      t_max: static number of steps.
      fence_x: float scalar, the x position of the fence (for ``fence_steps``).
      full: static; also keep the per-step :class:`Path` (traced seeds).
    Returns:
      the :class:`Record` (leading axis ``t_max + 1`` for ``states``, ``t_max`` for ``path``).
    """
    init = start(key, world, world_params)
    last, out = walk(key, world, world_params, agent.actions, jnp.arange(t_max), init, fence_x, full)
    nexts, path = out if full else (out, None)
    states = jnp.concatenate([init.xi.astype(jnp.uint8)[None], nexts])
    # The executed steps are the first n_active: the end of an episode is absorbing.
    return Record(states, last.n_active, last.state.done, last.bumps, last.fence, path)


def expand(rec: Record, agent: tables_lib.AgentTables, model: ddn_lib.DDN, params: RolloutParams) -> Trace:
    """The per-step :class:`Trace` of an epoch: its :class:`Record` with every surprise gathered from the tables.

    Step t's outcome is (x_t, a*(x_t), x_{t+1}); its C_S and s are the entries of x_{t+1}'s values in
    the row of x_t; its utility ``U(x_{t+1}, a)`` (eq:utility_function) picks the utility value g,
    whose C_S gives ``|C_U|``, signed by ``U >= MEU(x_t)`` (eq:Utility_surprise); ``IP_HV = Phi(-C_U)``;
    the per-step test rejects at ``C_S >= z_{1-alpha/2}`` (or the calibrated critical values); a
    latent event is ``C_U < 0`` and ``IP_HV >= threshold`` (or ``C_U <= -cu_critical``), at executed
    steps (SPEC §3-4). Without a :class:`Path` the positions, action values, bumps and the world's
    latent are zeros.

    Args:
      rec: the epoch's record; agent: the tables it ran with; model: the DDN behind them (``hv_prob``);
      params: floors, alpha, thresholds, utility weights.
    Returns:
      the :class:`Trace`, leading axis ``t_max``.
    """
    w = params.utility
    t_max = rec.states.shape[0] - 1
    xi = rec.states[:-1].astype(jnp.int32)
    xi_next = rec.states[1:].astype(jnp.int32)
    states = jnp.asarray(tables_lib.STATES)
    x, x_next = states[xi], states[xi_next]  # int32[T, 4]
    action, meu = agent.actions[xi], agent.meus[xi]
    cols = tables_lib.outcome_columns(x_next)  # [T, 4]
    s = jnp.take_along_axis(agent.s[xi], cols, axis=1)
    p_obs = jnp.take_along_axis(agent.p[xi], cols, axis=1)
    c_s = jnp.abs(s)
    u = utility.utility(x_next, action, w)
    group = utility.utility_group(x_next, w)
    cs_u = agent.cs_u[xi, group]
    c_u = jnp.where(u >= meu, cs_u, -cs_u)
    ip = surprise.influence_probability(c_u)
    reject = surprise.reject(c_s, params.alpha) if params.critical is None else c_s >= params.critical
    latent = (detection.latent_events(c_u, ip, True, params.detect_threshold) if params.cu_critical is None
              else (c_u < 0) & (c_u <= -params.cu_critical))
    t = jnp.arange(t_max)
    active = t < rec.n_active
    reached = rec.done & (t >= rec.n_active - 1)
    dtype = c_s.dtype
    if rec.path is None:
        zeros2 = jnp.zeros((t_max, 2), dtype)
        path = Path(zeros2, zeros2, zeros2, jnp.zeros(t_max, bool), jnp.zeros(t_max, bool))
    else:
        path = rec.path
    return Trace(
        pos=path.pos, pos_next=path.pos_next, x=x, x_next=x_next, action=action, action_value=path.action_value,
        bumped=path.bumped, utility=u, meu=meu, c_u=c_u, ip_hv=ip,
        hv_prob=ddn_lib.active_probability(model).reshape(N_STATES)[xi],
        c_s=c_s, s=s, p_value=surprise.p_value(c_s), reject=reject & active[:, None], latent=latent & active,
        p_obs=p_obs, p_u_obs=agent.p_u[xi, group], active=active, reached=reached, world_latent=path.world_latent,
    )


def rollout(key: Array, world: World, world_params, model: ddn_lib.DDN, params: RolloutParams, t_max: int,
            agent: tables_lib.AgentTables | None = None, policy: ddn_lib.Policy | None = None) -> Trace:
    """One epoch of one agent in ``world``, every step in full: :func:`record` with the path, then :func:`expand`.

    Args:
      key: PRNG key of this (seed, epoch); step t gives ``fold_in(key, t)`` to the world.
      world: a :class:`~acslwl_jax.engine.worlds.World` (static), e.g. ``worlds.detour.DETOUR``.
      world_params: its numeric parameters (``EnvParams`` for the detour, ``WorldParams`` for the model world).
      model: the agent's DDN (fixed during the epoch).
      params: rollout parameters (floors, alpha, thresholds, utility weights).
      t_max: static number of steps.
      agent: the model's tables under ``params`` when the caller has them (the phase-2 loop carries
        them from the last fit); None builds them (:func:`agent_of`) for ``policy``.
      policy: the agent's policy table when ``agent`` is None (None: MEU; see :func:`agent_of`).

    Returns:
      the epoch's :class:`Trace`, each field with leading axis ``t_max``.
    """
    agent = agent_of(model, params, policy) if agent is None else agent
    return expand(record(key, world, world_params, agent, t_max, full=True), agent, model, params)
