"""One seed's epoch of phase 2: MEU interaction, detection, XM structure and EM (SPEC §6).

One seed's epoch is a pure function (:func:`epoch_step`); every seed's randomness comes from
``fold_in(PRNGKey(experiment.seed), global_seed_index)``, then ``fold_in(., epoch)``, so its
results do not depend on which seeds share its batch.

Per seed and epoch e:

1. roll out one epoch with the current model (``rollout.rollout``);
2. latent events and the related variables of the epoch (``detection``);
3. the first epoch whose latent events relate at least one variable switches the hidden variable on
   with the XM structure (parents = children = related variables; §5.1.4); the structure is then
   kept (the paper's step "repeat (a) and (b), skipping (b.i)"). With ``em.max_hidden = 2`` a later
   epoch whose related set does not coincide with the first HV's adds a second HV
   (:func:`second_structure`; EM: :mod:`acslwl_jax.model.em_two`);
4. while the HV is on, EM re-estimates its CPTs from the prior on the data of ``em.data``
   (``epoch``: this epoch; ``cumulative``: every epoch so far, a buffer of ``t_max * max_epochs``
   transitions per seed; ``posterior``: this epoch, with the previous fits' counts in the prior);
5. a seed **converges** (``experiment.stop``, SPEC §6) when, after a fit made with the HV already
   on, ``stable`` (default): the MEU action of every state visited in this or the previous epoch is
   the same under both fits **and** the visit-weighted mean TV distance between the two fits over
   the columns visited in either epoch (``em.visited_tv(..., either=True)``) is below
   ``experiment.epoch_tol``; ``policy``: the first condition alone; ``visited_tv``: the TV over the
   columns visited in both epochs alone (it leaves out an action tried for the first time);
   ``max_change``: the largest CPT entry change is below ``epoch_tol``. A converged seed's later
   epochs are still simulated in lock-step with its final model but marked inactive and change
   nothing; a seed that reaches ``max_epochs`` without converging is *not converged*.

Batched (:func:`acslwl_jax.engine.batching.make_batched_epoch`), steps 1-3 run for every seed in
blocks of ``batching.LANES``; step 4 runs only for the seeds that fit this epoch, gathered into
blocks, and writes their new model and policy (``ddn.Policy``, the MEU decision of every state,
looked up by the next rollout) back in place; step 5 is elementwise. Every seed gets the bits of
the per-seed definition :func:`epoch_step` (tested). The host loop over chunks and epochs is
:func:`acslwl_jax.engine.experiment.run_phase2`.

The no-fence control (``experiment.control = no_fence``, claim 0 of SPEC §7) plays epoch 0 of the
same seeds (same keys) with ``env.barrier = false``: the same compiled epoch with other numeric
parameters, so it costs one epoch and no compilation.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.engine import rollout, summary, worlds
from acslwl_jax.engine.worlds import model_world
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import detection, em, em_card, em_two, planning
from acslwl_jax.model import tables as tables_lib
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_SA, OBS_CARDS


@dataclasses.dataclass(frozen=True)
class Static:
    """Everything that sets a shape or selects code: fixed before tracing."""

    t_max: int
    max_epochs: int
    test: str
    min_rejections: int
    em_method: str
    em_init: str
    em_max_iters: int
    em_update_hv0: bool
    em_data: str
    em_steps: int
    em_learning_rate: float
    env_kind: str = "detour"  # detour | model_world (observations sampled from a known DDN)
    em_hv_estimator: str = "map"  # map | mle (SPEC §5)
    stop: str = "stable"  # stable | policy | visited_tv | max_change (SPEC §6)
    em_tying: str = "none"  # none | shared | hierarchical (SPEC §5, em.tying)
    em_tie_steps: int = 30  # L-BFGS iterations of a tied M-step (em.tie_steps)
    horizon: int = 1  # planning horizon H of every policy table (agent.horizon; 1 = MEU)
    sensor_noise: float = 0.0  # env.sensor_noise (detour world): SD of the D / HA noise in bins
    actuator_noise: float = 0.0  # env.actuator_noise (detour world): SD of the action-value noise
    refit_every: int = 0  # em.refit_every: refit and rebuild the tables every K executed steps (0: once per epoch)
    patch_box: tuple | None = None  # env.patch_box when env.patch (detour world): (x0, y0, x1, y1); None: no patch
    patch_factor: float = 1.0  # env.patch_factor: share of a forward step carried out inside the patch
    max_hidden: int = 1  # em.max_hidden: 1 (the paper) | 2 (a second binary HV, issue 24; the joint layout)
    hv2_rule: str = "differs"  # em.hv2_rule: when a set adds HV2, differs (R2 != R1) | new_variable (R2 not within R1)
    hv2_init: str = "residual"  # em.hv2_init: E-step 0 of HV2, residual (what HV1 leaves) | influenced (IP_HV > 0.5)

    @property
    def n_data(self) -> int:
        """Transitions in the EM buffer: ``t_max * max_epochs`` for cumulative, else ``t_max``."""
        return self.t_max * (self.max_epochs if self.em_data == "cumulative" else 1)


class PhaseParams(NamedTuple):
    """Numeric parameters of phase 2 (a pytree)."""

    rollout: rollout.RolloutParams
    em: em.EMParams
    epoch_tol: Array
    world: model_world.WorldParams  # the model world (built for every kind, so the pytree is the same)
    gamma: Array = 0.9  # float: discount of the planning backups (agent.gamma; unused when horizon = 1)


class SecondHV(NamedTuple):
    """The second hidden variable of one seed (``em.max_hidden = 2``; :mod:`acslwl_jax.model.em_two`)."""

    on: Array  # bool: HV2 has been added
    detect_epoch: Array  # int32: epoch whose detection added HV2 (-1: none yet)
    related: Array  # bool[4]: HV2's parents = children (XM), R2


def no_second_hv() -> SecondHV:
    """A seed without HV2."""
    return SecondHV(jnp.array(False), jnp.array(-1, jnp.int32), jnp.zeros(4, bool))


HV2_RULES = ("differs", "new_variable")  # em.hv2_rule


def second_structure(second: SecondHV, learning, hv_on, related1, related, epoch,
                     rule: str = "differs") -> tuple[SecondHV, Array]:
    """The structure step of HV2 (docs/model-choices.md, "Two hidden variables"): at the end of an epoch
    played with HV1 and without HV2, latent events whose related set ``related`` is non-empty and does
    not coincide with HV1's add HV2 with the XM structure on ``related``; it is then kept, as HV1's.

    "Do not coincide" (``rule``, ``em.hv2_rule``): ``differs`` (default), ``related != related1``, the
    paper's "two latent variables will be distinct if they do not completely coincide in the observed
    variables with surprises"; ``new_variable``, ``related`` holds a variable ``related1`` does not (a
    proper subset of HV1's set, which HV1 may explain, adds nothing).

    Args:
      second: the seed's :class:`SecondHV`; learning, hv_on: bool (the seed learns; HV1 was on during the
      epoch); related1, related: bool[4], HV1's set and this epoch's; epoch: int32; rule: static.
    Returns:
      ``(second, add2)``: the next :class:`SecondHV` and bool, HV2 added at the end of this epoch.
    """
    if rule == "differs":
        distinct = jnp.any(related != related1)
    elif rule == "new_variable":
        distinct = jnp.any(related & ~related1)
    else:
        raise ValueError(f"em.hv2_rule must be one of {HV2_RULES}, got {rule!r}")
    add2 = learning & hv_on & ~second.on & jnp.any(related) & distinct
    return SecondHV(second.on | add2, jnp.where(add2, epoch, second.detect_epoch).astype(jnp.int32),
                    jnp.where(add2, related, second.related)), add2


class SeedCarry(NamedTuple):
    """What one seed carries from epoch to epoch.

    EM's prior (the initial DDN) is not part of it: it never changes, so it is an argument of the
    epoch, shared by all seeds (one copy) or given per seed (``priors_per_seed``).
    """

    model: ddn_lib.DDN  # the current DDN
    agent: tables_lib.AgentTables  # its MEU decision and surprise tables (what the next epoch looks up)
    hv_on: Array  # bool: the hidden variable has been added
    detect_epoch: Array  # int32: epoch whose detection added the HV (-1: none yet)
    related: Array  # bool[4]: the HV's parents = children (XM)
    stopped: Array  # bool: CPTs converged between epochs; later epochs change nothing
    data: em.Transitions  # EM data buffer (n_data transitions)
    stop_epoch: Array  # int32: epoch at whose end the seed stopped (-1: not stopped)
    visits: em.Visits  # visit counts of the last epoch played (visited_tv, policy)
    counts: em.Counts | None  # em.data=posterior: the previous fits' weighted counts (else None)
    em_visits: Array  # float[5, 11, 2, 2]: transitions per state x_t in the data of the last fit
    em_iterations: Array  # int32: EM iterations of the last fit (0 before the first): the order of EM's blocks
    second: SecondHV | None = None  # em.max_hidden = 2: the second HV (None with one HV)


class EpochSummary(NamedTuple):
    """One row per (seed, epoch); every field a scalar or a short vector per seed."""

    epoch_active: Array  # bool: the seed was still learning at the start of this epoch
    hv_active: Array  # bool: the epoch was played with the HV in the model
    steps: Array  # int32: executed steps
    reached: Array  # bool: target reached
    bumps: Array  # int32: BarrierImpact activations
    right_share: Array  # float: share of executed steps with Step Aside to the right (SA > 5)
    aside_share: Array  # float: share of executed steps with any Step Aside (SA != 5)
    mean_forward: Array  # float: mean SF category
    n_latent: Array  # int32: latent events
    first_latent_step: Array  # int32: step of the first latent event (-1: none)
    detected: Array  # bool: at least one latent event
    related: Array  # bool[4]: variables related at this epoch's latent events
    reject_at_latent: Array  # int32[4]: per-step rejections at latent events
    pooled_z: Array  # float[4]: pooled statistic over the latent events
    n_reject: Array  # int32[4]: per-step rejections at all executed steps
    mean_cs: Array  # float[4]: mean C_S over executed steps
    mean_abs_cu: Array  # float: mean |C_U| over executed steps
    mean_cu: Array  # float: mean C_U over executed steps
    hv_added: Array  # bool: the HV was switched on at the end of this epoch
    em_ran: Array  # bool: EM ran at the end of this epoch
    em_iterations: Array  # int32
    em_loglik: Array  # float: final weighted complete-data log-likelihood
    em_marginal_loglik: Array  # float: weighted marginal log-likelihood (HV summed out)
    cpt_change: Array  # float: largest CPT change made at the end of this epoch
    stopped: Array  # bool: the seed stopped learning at the end of this epoch (or before)
    visited_tv: Array  # float: em.visited_tv of this epoch's fit against the previous (-1: no fit)
    policy_change: Array  # float: share of states visited in this/previous epoch whose MEU action changed (-1: no fit)
    stop_metric: Array  # float: the metric of experiment.stop (-1: no fit)
    fence_steps: Array  # int32: executed steps with the agent still left of the fence (x < fence x)
    reject_share: Array  # float[5]: share of executed steps whose test rejects (D, HA, BT, TVF, |C_U|)
    n_impossible: Array  # int32[5]: executed steps whose outcome had model probability 0 (before floors)
    cs_median: Array  # float[5]: median C_S (|C_U|) over executed steps with a possible outcome
    cs_trimmed: Array  # float[5]: 10 % trimmed mean of the same
    visited_tv_either: Array  # float: em.visited_tv(either=True) of this epoch's fit against the previous (-1: no fit)
    surprisal: Array  # float[5]: mean -log p of the observed outcome over executed steps with p > 0 (SPEC §7)


#: Integer type of the categories (at most 11) held in the cumulative EM buffer: 18 B instead of 40 B
#: of a transition's x, x' and action (widened back to int32 before EM reads them).
BUFFER_INT = jnp.int8


def empty_transitions(n: int) -> em.Transitions:
    """An all-invalid EM data buffer of n transitions (categories as :data:`BUFFER_INT`)."""
    return em.Transitions(
        x=jnp.zeros((n, 4), BUFFER_INT), x_next=jnp.zeros((n, 4), BUFFER_INT),
        action=jnp.zeros((n, 2), BUFFER_INT), ip_hv=jnp.zeros((n,), float),
        utility=jnp.zeros((n,), float), valid=jnp.zeros((n,), bool), first=jnp.zeros((n,), bool),
    )


def trace_transitions(trace: rollout.Trace) -> em.Transitions:
    """The EM data of one epoch's trace (T transitions, first one flagged)."""
    first = jnp.zeros(trace.active.shape, bool).at[0].set(True)
    return em.Transitions(trace.x, trace.x_next, trace.action, trace.ip_hv, trace.utility,
                          trace.active, first)


def policy_of(model: ddn_lib.DDN, params: PhaseParams, static: Static) -> ddn_lib.Policy:
    """The policy table of a model: MEU (``static.horizon = 1``) or ``static.horizon`` finite-horizon
    backups with discount ``params.gamma`` (:func:`acslwl_jax.model.planning.policy_of`, SPEC §5)."""
    return planning.policy_of(model, params.rollout.utility, static.horizon, params.gamma)


def agent_of(model: ddn_lib.DDN, params: PhaseParams, static: Static) -> tables_lib.AgentTables:
    """The agent's tables of a model (:func:`acslwl_jax.engine.rollout.agent_of`) for its policy
    :func:`policy_of` (MEU, or the planned policy with ``agent.horizon > 1``)."""
    return rollout.agent_of(model, params.rollout, policy_of(model, params, static))


def init_carry(prior: ddn_lib.DDN, static: Static, params: rollout.RolloutParams | None = None,
               agent: tables_lib.AgentTables | None = None) -> SeedCarry:
    """The carry of one seed before its first epoch: the model is ``prior``, its tables ``agent``
    (:func:`agent_of`; the caller builds them, once for all seeds when they share the prior), or
    without them the MEU tables under the rollout's utility weights and floors ``params`` (only with
    ``static.horizon = 1``)."""
    dtype = prior.hv.dtype
    visits = em.visit_counts(empty_transitions(1), dtype)
    counts = em.zero_counts(dtype) if static.em_data == "posterior" else None
    if agent is None and (static.horizon != 1 or params is None):
        raise ValueError("init_carry needs the agent tables of the prior (epoch.agent_of) when agent.horizon > 1 "
                         "or without the rollout parameters")
    agent = rollout.agent_of(prior, params) if agent is None else agent
    return SeedCarry(prior, agent, jnp.array(False), jnp.array(-1, jnp.int32), jnp.zeros(4, bool),
                     jnp.array(False), empty_transitions(static.n_data), jnp.array(-1, jnp.int32),
                     visits, counts, jnp.zeros(OBS_CARDS, dtype), jnp.zeros((), jnp.int32),
                     no_second_hv() if static.max_hidden == 2 else None)


def policy_actions(policy: ddn_lib.Policy) -> Array:
    """MEU action (flat index sf * 11 + sa) of every state x_t of a :class:`~acslwl_jax.model.ddn.Policy`.
    int32[5, 11, 2, 2]."""
    return policy.action[..., 0] * N_SA + policy.action[..., 1]


def policy_change(new: ddn_lib.Policy, old: ddn_lib.Policy, visited: Array) -> Array:
    """Share of the ``visited`` states (bool[5, 11, 2, 2]) whose MEU action differs between two policies."""
    changed = (policy_actions(new) != policy_actions(old)) & visited
    return jnp.sum(changed) / jnp.maximum(jnp.sum(visited), 1)


class Pending(NamedTuple):
    """One seed's epoch after the rollout and before EM (:func:`observe_epoch`)."""

    key_em: Array  # PRNG key of this epoch's fit
    learning: Array  # bool: the seed had not stopped at the start of the epoch
    add: Array  # bool: this epoch adds the HV
    hv_on: Array  # bool: the HV is on after this epoch's structure step
    mask: Array  # bool[4]: the HV's parents = children (XM)
    run_em: Array  # bool: EM runs at the end of this epoch (learning and HV on)
    new: em.Transitions  # this epoch's transitions (t_max)
    visits: em.Visits  # visit counts of this epoch's transitions
    second: SecondHV | None = None  # em.max_hidden = 2: HV2 after this epoch's structure step
    add2: Array | None = None  # em.max_hidden = 2: bool, this epoch adds HV2


class FitOutcome(NamedTuple):
    """What EM at the end of an epoch gives one seed (:func:`fit_epoch`; :func:`no_fit` without EM)."""

    model: ddn_lib.DDN  # the fitted DDN (the current one without EM)
    agent: tables_lib.AgentTables  # its MEU decisions and surprise tables
    iterations: Array  # int32: EM iterations (0 without EM)
    loglik: Array  # float: final weighted complete-data log-likelihood (0 without EM)
    marginal_loglik: Array  # float: weighted marginal log-likelihood (0 without EM)
    change: Array  # float: largest CPT change (0 without EM)
    visited_tv: Array  # float: em.visited_tv against the current model (-1 without EM)
    policy_change: Array  # float: share of visited states whose MEU action changed (-1 without EM)
    counts: em.Counts | None  # em.data=posterior: the counts with this fit's joined
    em_visits: Array  # float[5, 11, 2, 2]: transitions per state x_t in the data of the last fit
    visited_tv_either: Array  # float: em.visited_tv(either=True) against the current model (-1 without EM)


def world_of(static: Static, params: PhaseParams):
    """The world of ``static.env_kind`` and its parameters: ``(world, world_params)``."""
    if static.env_kind == "model_world":
        return worlds.world_of("model_world"), params.world
    return (worlds.world_of(static.env_kind, sensor_noise=static.sensor_noise, actuator_noise=static.actuator_noise,
                            patch_box=static.patch_box, patch_factor=static.patch_factor),
            params.rollout.env)


def observe_epoch(carry: SeedCarry, key: Array, epoch: Array, params: PhaseParams, static: Static,
                  full: bool = False, prior: ddn_lib.DDN | None = None):
    """Steps 1-3 of one seed's epoch: rollout with the carried tables, detection, structure, EM data.

    ``full`` (static): record the positions too (the trace of a traced seed); without it the
    trace's positions, action values and bumps are zeros (a chunk without traced seeds drops it).
    With ``static.refit_every = K`` in ``(0, t_max)`` the rollout is :func:`refit_rollout` (the
    model refitted from ``prior`` every K steps of an epoch played with the HV; ``prior`` is then
    required); ``K = 0`` or ``K >= t_max`` (one segment: no refit within the epoch) is the plain epoch.

    Returns:
      ``(trace, stats, pending)``: the epoch's trace, its summary columns (a dict of scalars and
      short vectors) and the :class:`Pending` state that :func:`fit_epoch` and
      :func:`finish_epoch` take.
    """
    key_epoch = jax.random.fold_in(key, epoch)
    key_roll, key_em = jax.random.split(key_epoch)
    world, world_params = world_of(static, params)
    fence_x = jnp.mean(params.rollout.env.spike_centres[:, 0])
    learning = ~carry.stopped
    if n_segments(static) > 1:
        if prior is None:
            raise ValueError("observe_epoch with em.refit_every > 0 needs EM's prior")
        rec, trace = refit_rollout(carry, key_roll, key_em, epoch, world, world_params, fence_x, params, static,
                                   prior, full)
    else:
        rec = rollout.record(key_roll, world, world_params, carry.agent, static.t_max, fence_x, full)
        trace = rollout.expand(rec, carry.agent, carry.model, params.rollout)
    related = detection.related_variables(trace.reject, trace.s, trace.latent, params.rollout.alpha,
                                          test=static.test, min_rejections=static.min_rejections,
                                          pooled_critical=params.rollout.pooled_critical)
    stats = summary.summarise(trace, rec, related, params.rollout.alpha)

    add, hv_on, mask, second, add2 = structure_step(carry, learning, related, epoch, static.hv2_rule)

    new = trace_transitions(trace)
    visits = em.visit_counts(new, carry.model.hv.dtype)
    pending = Pending(key_em, learning, add, hv_on, mask, learning & hv_on, new, visits, second, add2)
    return trace, stats, pending


def structure_step(carry: SeedCarry, learning, related, epoch, hv2_rule: str = "differs"):
    """Step 3 of an epoch, the structure (§5.1.4): the first epoch whose latent events relate a variable
    adds the HV with the XM structure on them (then kept); with ``em.max_hidden = 2`` a later epoch may
    add HV2 (:func:`second_structure`).

    Args:
      carry: the seed's :class:`SeedCarry` before the epoch; learning: bool; related: bool[4], this
      epoch's related variables (:func:`acslwl_jax.model.detection.related_variables`); epoch: int32;
      hv2_rule: static, ``em.hv2_rule`` (:func:`second_structure`).
    Returns:
      ``(add, hv_on, mask, second, add2)``: HV1 added now, HV1 on, HV1's set; HV2's :class:`SecondHV`
      and whether it is added now (both None with one HV).
    """
    add = learning & ~carry.hv_on & jnp.any(related)
    hv_on = carry.hv_on | add
    mask = jnp.where(add, related, carry.related)
    second, add2 = carry.second, None
    if second is not None:  # em.max_hidden = 2
        second, add2 = second_structure(second, learning, carry.hv_on, carry.related, related, epoch, hv2_rule)
    return add, hv_on, mask, second, add2


def n_segments(static: Static) -> int:
    """Segments of ``em.refit_every`` steps in an epoch: ``ceil(t_max / refit_every)`` (1 without refits)."""
    k = static.refit_every
    return 1 if k <= 0 else -(-static.t_max // k)


def refit_rollout(carry: SeedCarry, key_roll: Array, key_em: Array, epoch: Array, world, world_params, fence_x,
                  params: PhaseParams, static: Static, prior: ddn_lib.DDN, full: bool = False):
    """One epoch in segments of K = ``em.refit_every`` steps, the model refitted after each (issue #25).

    The epoch is one ``lax.scan`` over ``n_segments`` segments; segment j plays steps
    ``[jK, (j+1)K)`` (with the step keys of :func:`rollout.record`, so the world's randomness is that
    of the unsegmented epoch) under the model of segment j, and its steps' surprises are scored
    against that model. After every segment but the last, a seed that plays this epoch with the HV
    (``carry.hv_on``) and still learns refits EM from ``prior`` on the data of ``em.data`` as if the
    epoch ended after the steps played so far (:func:`fit_epoch`, key ``fold_in(key_em, j + 1)``) and
    the next segment uses the new tables; a seed without the HV keeps its model. The end-of-epoch fit
    (step 4) is unchanged: from the prior on the whole epoch's data, and compared by the stop rule
    with the model the epoch started with. With one segment (``refit_every >= t_max``) there is no
    refit, and :func:`observe_epoch` plays the plain epoch instead.

    Returns:
      ``(record, trace)``: the epoch's :class:`~acslwl_jax.engine.rollout.Record` and
      :class:`~acslwl_jax.engine.rollout.Trace` (leading axis ``t_max``).
    """
    k, t_max = static.refit_every, static.t_max
    n_seg = n_segments(static)
    padded = n_seg * k
    rp = params.rollout
    init = rollout.start(key_roll, world, world_params)
    states = jnp.zeros((padded + 1,), jnp.uint8).at[0].set(init.xi.astype(jnp.uint8))
    empty = jax.eval_shape(lambda: rollout.expand(rollout.Record(states, init.n_active, init.state.done, init.bumps,
                                                                 init.fence, None), carry.agent, carry.model, rp))
    trace0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), empty)
    refits = carry.hv_on & ~carry.stopped
    t = jnp.arange(padded)

    def segment(c, j):
        w, states, trace, model, agent = c
        steps = j * k + jnp.arange(k)
        w, out = rollout.walk(key_roll, world, world_params, agent.actions, steps, w, fence_x, full, t_max)
        nexts, path = out if full else (out, None)
        states = jax.lax.dynamic_update_slice_in_dim(states, nexts, j * k + 1, 0)
        rec = rollout.Record(states, w.n_active, w.state.done, w.bumps, w.fence, None)
        seg = rollout.expand(rec, agent, model, rp)  # every step scored; this segment's rows are kept
        here = (t >= j * k) & (t < (j + 1) * k)
        trace = jax.tree.map(lambda old, new: jnp.where(here.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                             trace, seg)

        def refit(_):
            played = jax.tree.map(lambda a: a[:t_max], trace)
            new = trace_transitions(played)
            data = epoch_data(carry.data, new, epoch, static)
            pend = Pending(jax.random.fold_in(key_em, j + 1), ~carry.stopped, jnp.array(False), carry.hv_on,
                           carry.related, refits, new, em.visit_counts(new, carry.model.hv.dtype), carry.second,
                           None if carry.second is None else jnp.array(False))
            fit = fit_epoch(carry, pend, data, prior, params, static, epoch)
            pick = lambda a, b: jnp.where(refits, a, b)  # noqa: E731
            return jax.tree.map(pick, fit.model, model), jax.tree.map(pick, fit.agent, agent)

        model, agent = jax.lax.cond(j < n_seg - 1, refit, lambda _: (model, agent), None)
        return (w, states, trace, model, agent), path

    (w, states, trace, _, _), paths = jax.lax.scan(segment, (init, states, trace0, carry.model, carry.agent),
                                                   jnp.arange(n_seg))
    path = None
    if full:
        path = jax.tree.map(lambda a: a.reshape((padded,) + a.shape[2:])[:t_max], paths)
        trace = trace._replace(pos=path.pos, pos_next=path.pos_next, action_value=path.action_value,
                               bumped=path.bumped, world_latent=path.world_latent)
    rec = rollout.Record(states[: t_max + 1], w.n_active, w.state.done, w.bumps, w.fence, path)
    trace = jax.tree.map(lambda a: a[:t_max], trace)
    return rec, trace


def epoch_data(buffer: em.Transitions, new: em.Transitions, epoch: Array, static: Static) -> em.Transitions:
    """EM's data after an epoch (``em.data``): this epoch's ``new`` transitions (``epoch``,
    ``posterior``), or the ``cumulative`` buffer of every epoch so far (``new`` written at
    ``epoch * t_max``). Leaves [n_data, ...]."""
    if static.em_data != "cumulative":
        return new
    start = epoch * static.t_max
    return jax.tree.map(lambda buf, d: jax.lax.dynamic_update_slice_in_dim(buf, d.astype(buf.dtype), start, 0),
                        buffer, new)


def widen(data: em.Transitions) -> em.Transitions:
    """EM data with int32 categories (the buffer stores them as :data:`BUFFER_INT`)."""
    return data._replace(x=data.x.astype(jnp.int32), x_next=data.x_next.astype(jnp.int32),
                         action=data.action.astype(jnp.int32))


def fit_epoch(carry: SeedCarry, pending: Pending, data: em.Transitions, prior: ddn_lib.DDN,
              params: PhaseParams, static: Static, epoch: Array) -> FitOutcome:
    """Step 4 of one seed's epoch, as if EM runs: EM from ``prior`` on ``data`` (:func:`epoch_data`),
    the new tables, and the convergence metrics against the current model (SPEC §5-§6).

    With ``em.data=cumulative`` EM reads the epochs played so far (``epoch + 1`` chunks of
    ``t_max`` transitions, :class:`~acslwl_jax.model.em.Prefix`): the rest of the buffer is empty."""
    mask = pending.mask
    data = widen(data)
    prefix = em.Prefix(epoch + 1, static.t_max) if static.em_data == "cumulative" else None
    if pending.second is not None:  # em.max_hidden = 2: two binary HVs in the joint layout (issue 24)
        em_two.fit_check(static.em_method, static.em_tying, carry.counts)
        fitted, result = em_two.fit(pending.key_em, prior, data, mask, pending.second.related, pending.second.on,
                                    params.em, init=static.em_init, max_iters=static.em_max_iters,
                                    update_hv0=static.em_update_hv0, hv_estimator=static.em_hv_estimator,
                                    prefix=prefix, hv2_init=static.hv2_init)
    else:
        fit = em.fit if ddn_lib.hv_card(prior) == 2 else em_card.fit  # em.hv_card (issue 24)
        fitted, result = fit(pending.key_em, prior, data, mask, mask, params.em, method=static.em_method,
                             init=static.em_init, max_iters=static.em_max_iters,
                             update_hv0=static.em_update_hv0, steps=static.em_steps,
                             learning_rate=static.em_learning_rate, track_objective=False,
                             extra=carry.counts, hv_estimator=static.em_hv_estimator,
                             tying=static.em_tying, tie_steps=static.em_tie_steps, prefix=prefix)
    dtype = fitted.hv.dtype
    counts = carry.counts
    fit_visits = em.visit_counts(data, dtype, prefix).hv  # the states the fit saw (claim 3)
    if static.em_data == "posterior":
        # This fit's counts under its final imputation join the prior of the next fit.
        weights = em.transition_weights(data.utility, data.valid, data.first).astype(dtype)
        fit_counts = em.sufficient_counts(data, weights, result.hv_assign, dtype)
        counts = jax.tree.map(lambda c, f: c + f, carry.counts, fit_counts)
        fit_visits = fit_visits + carry.counts.hv_total
    agent = agent_of(fitted, params, static)
    metrics = convergence_metrics(fitted, agent.policy, carry.model, carry.agent.policy, carry.visits, pending.visits)
    return FitOutcome(
        model=fitted, agent=agent, iterations=result.iterations.astype(jnp.int32),
        loglik=result.final_loglik, marginal_loglik=result.marginal_loglik,
        change=metrics["change"], visited_tv=metrics["visited_tv"], policy_change=metrics["policy_change"],
        counts=counts, em_visits=fit_visits, visited_tv_either=metrics["visited_tv_either"],
    )


def convergence_metrics(new: ddn_lib.DDN, new_policy: ddn_lib.Policy, old: ddn_lib.DDN,
                        old_policy: ddn_lib.Policy, visits_prev: em.Visits, visits_now: em.Visits) -> dict:
    """The metrics of ``experiment.stop`` between two fits (SPEC §6), as float scalars.

    ``change``: the largest CPT entry change (``em.max_parameter_change``); ``visited_tv`` /
    ``visited_tv_either``: the visit-weighted TV over the columns visited in both / either of the two
    epochs (``em.visited_tv``); ``policy_change``: the share of the states visited in either epoch whose
    MEU action differs between the two policies (:func:`policy_change`).

    Args:
      new, new_policy: this epoch's fit and its MEU decisions; old, old_policy: the previous ones.
      visits_prev, visits_now: :class:`~acslwl_jax.model.em.Visits` of the previous epoch and this one.
    """
    visited_states = (visits_prev.hv > 0) | (visits_now.hv > 0)
    return dict(change=em.max_parameter_change(new, old),
                visited_tv=em.visited_tv(new, old, visits_prev, visits_now),
                visited_tv_either=em.visited_tv(new, old, visits_prev, visits_now, either=True),
                policy_change=policy_change(new_policy, old_policy, visited_states).astype(new.hv.dtype))


def stop_rule(stop: str, metrics, epoch_tol) -> tuple[Array, Array]:
    """``(metric, converged)`` of the ``experiment.stop`` rule ``stop`` on :func:`convergence_metrics`
    (a dict or a :class:`FitOutcome`; SPEC §6):

    * ``stable`` (default): ``policy_change == 0`` **and** ``visited_tv_either < epoch_tol`` (metric: the TV);
    * ``policy``: ``policy_change == 0`` (metric: policy_change);
    * ``visited_tv``: ``visited_tv < epoch_tol``; ``max_change``: ``change < epoch_tol``.
    """
    get = metrics.get if isinstance(metrics, dict) else lambda k: getattr(metrics, k)
    if stop == "stable":
        return get("visited_tv_either"), (get("policy_change") <= 0.0) & (get("visited_tv_either") < epoch_tol)
    if stop == "visited_tv":
        return get("visited_tv"), get("visited_tv") < epoch_tol
    if stop == "max_change":
        return get("change"), get("change") < epoch_tol
    if stop == "policy":
        return get("policy_change"), get("policy_change") <= 0.0
    raise ValueError(f"experiment.stop must be stable, policy, visited_tv or max_change, got {stop!r}")


def no_fit(carry: SeedCarry) -> FitOutcome:
    """The :class:`FitOutcome` of a seed without EM this epoch: nothing changes."""
    dtype = carry.model.hv.dtype
    zero = jnp.zeros((), dtype)
    return FitOutcome(carry.model, carry.agent, jnp.zeros((), jnp.int32), zero, zero, zero,
                      jnp.full((), -1.0, dtype), jnp.full((), -1.0, dtype), carry.counts, carry.em_visits,
                      jnp.full((), -1.0, dtype))


def finish_epoch(carry: SeedCarry, pending: Pending, data: em.Transitions, fit: FitOutcome, stats: dict,
                 epoch: Array, params: PhaseParams, static: Static):
    """Step 5 of one seed's epoch: the stopping rule (SPEC §6), the next carry and the summary row.

    Elementwise selections only (no arithmetic that could round differently under another
    batching), so the batched epoch applies it with a plain ``vmap``.

    Returns:
      ``(carry, summary)``: the next :class:`SeedCarry` and the :class:`EpochSummary`.
    """
    run_em = pending.run_em
    metric, converged = stop_rule(static.stop, fit, params.epoch_tol)
    metric = jnp.where(run_em, metric, -1.0)
    # A seed stops after a fit made with the HV already on (the first fit compares with no HV).
    stop_now = pending.learning & carry.hv_on & run_em & converged
    if pending.add2 is not None:  # nor after the first fit with HV2 (em.max_hidden = 2)
        stop_now = stop_now & ~pending.add2
    stopped = carry.stopped | stop_now

    row = EpochSummary(
        epoch_active=pending.learning, hv_active=carry.hv_on, hv_added=pending.add, em_ran=run_em,
        em_iterations=fit.iterations, em_loglik=fit.loglik, em_marginal_loglik=fit.marginal_loglik,
        cpt_change=fit.change, stopped=stopped, visited_tv=fit.visited_tv, policy_change=fit.policy_change,
        stop_metric=metric, visited_tv_either=fit.visited_tv_either, **stats,
    )
    new_carry = SeedCarry(fit.model, fit.agent, pending.hv_on,
                          jnp.where(pending.add, epoch, carry.detect_epoch).astype(jnp.int32), pending.mask,
                          stopped, data if static.em_data == "cumulative" else carry.data,
                          jnp.where(stop_now, epoch, carry.stop_epoch).astype(jnp.int32), pending.visits,
                          fit.counts, fit.em_visits, jnp.where(run_em, fit.iterations, carry.em_iterations),
                          pending.second)
    return new_carry, row


def epoch_step(carry: SeedCarry, key: Array, epoch: Array, params: PhaseParams, static: Static,
               prior: ddn_lib.DDN):
    """One epoch of one seed: rollout, detection, structure, EM, stopping (steps 1-5 above).

    The per-seed definition: EM is computed and selected by ``run_em``. The batched epoch
    (:func:`make_batched_epoch`) gives every seed the same numbers but runs EM only for the seeds
    that need it (:func:`compacted`).

    Args:
      carry: the seed's :class:`SeedCarry`.
      key: the seed's PRNG key; this epoch uses ``fold_in(key, epoch)``.
      epoch: int32 scalar epoch index.
      params: numeric parameters; static: the static configuration.
      prior: EM's prior, the seed's initial DDN.

    Returns:
      ``(carry, summary, trace)``: the next carry, an :class:`EpochSummary` and the epoch's trace.
    """
    trace, stats, pending = observe_epoch(carry, key, epoch, params, static, full=True, prior=prior)
    data = epoch_data(carry.data, pending.new, epoch, static)
    fit = jax.tree.map(lambda a, b: jnp.where(pending.run_em, a, b),
                       fit_epoch(carry, pending, data, prior, params, static, epoch), no_fit(carry))
    new_carry, row = finish_epoch(carry, pending, data, fit, stats, epoch, params, static)
    return new_carry, row, trace
