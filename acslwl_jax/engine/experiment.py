"""Phase 2 for a batch of seeds: epochs of MEU interaction, detection, XM structure and EM (SPEC §6).

One seed's epoch is a pure function (:func:`epoch_step`); the batch is ``jax.vmap`` over seeds
and jitted once. The host loops over seed chunks (bounded memory) and epochs (progress), so the
per-seed results do not depend on the chunk size: every seed's randomness comes from
``fold_in(PRNGKey(experiment.seed), global_seed_index)``, then ``fold_in(., epoch)``.

Per seed and epoch e:

1. roll out one epoch with the current model (``rollout.rollout``);
2. latent events and the related variables of the epoch (``detection``);
3. the first epoch whose latent events relate at least one variable switches the hidden variable on
   with the XM structure (parents = children = related variables; §5.1.4); the structure is then
   kept (the paper's step "repeat (a) and (b), skipping (b.i)");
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

Batched (:func:`make_batched_epoch`), steps 1-3 run for every seed in blocks of :data:`LANES`
(:func:`blocked`); step 4 runs only for the seeds that fit this epoch, gathered into blocks
(:func:`compacted`), and writes their new model and policy (``ddn.Policy``, the MEU decision of
every state, looked up by the next rollout) back in place; step 5 is elementwise. Every seed gets
the bits of the per-seed definition :func:`epoch_step` (tested).

The no-fence control (``experiment.control = no_fence``, claim 0 of SPEC §7) plays epoch 0 of the
same seeds (same keys) with ``env.barrier = false``: the same compiled epoch with other numeric
parameters, so it costs one epoch and no compilation.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine import rollout, world
from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import detection, em, planning, surprise, utility
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_SA, OBS_CARDS, SA_STRAIGHT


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

    @property
    def n_data(self) -> int:
        """Transitions in the EM buffer: ``t_max * max_epochs`` for cumulative, else ``t_max``."""
        return self.t_max * (self.max_epochs if self.em_data == "cumulative" else 1)


class PhaseParams(NamedTuple):
    """Numeric parameters of phase 2 (a pytree)."""

    rollout: rollout.RolloutParams
    em: em.EMParams
    epoch_tol: Array
    world: world.WorldParams  # the model world (built for every kind, so the pytree is the same)
    gamma: Array = 0.9  # float: discount of the planning backups (agent.gamma; unused when horizon = 1)


class SeedCarry(NamedTuple):
    """What one seed carries from epoch to epoch.

    EM's prior (the initial DDN) is not part of it: it never changes, so it is an argument of the
    epoch, shared by all seeds (one copy) or given per seed (``priors_per_seed``).
    """

    model: ddn_lib.DDN  # the current DDN
    policy: ddn_lib.Policy  # the decision of every state under ``model`` (the next epoch's policy)
    hv_on: Array  # bool: the hidden variable has been added
    detect_epoch: Array  # int32: epoch whose detection added the HV (-1: none yet)
    related: Array  # bool[4]: the HV's parents = children (XM)
    stopped: Array  # bool: CPTs converged between epochs; later epochs change nothing
    data: em.Transitions  # EM data buffer (n_data transitions)
    stop_epoch: Array  # int32: epoch at whose end the seed stopped (-1: not stopped)
    visits: em.Visits  # visit counts of the last epoch played (visited_tv, policy)
    counts: em.Counts | None  # em.data=posterior: the previous fits' weighted counts (else None)
    em_visits: Array  # float[5, 11, 2, 2]: transitions per state x_t in the data of the last fit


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


def init_carry(prior: ddn_lib.DDN, static: Static, w: utility.Utility = utility.PAPER_UTILITY,
               policy: ddn_lib.Policy | None = None) -> SeedCarry:
    """The carry of one seed before its first epoch: the model is ``prior``, its policy ``policy``
    (:func:`policy_of`; the caller computes it, once for all seeds when they share the prior), or
    without one the MEU policy under the utility weights ``w`` (only with ``static.horizon = 1``)."""
    dtype = prior.hv.dtype
    visits = em.visit_counts(empty_transitions(1), dtype)
    counts = em.zero_counts(dtype) if static.em_data == "posterior" else None
    if policy is None and static.horizon != 1:
        raise ValueError("init_carry needs the policy of the prior when agent.horizon > 1 (experiment.policy_of)")
    policy = ddn_lib.policy_of(prior, w) if policy is None else policy
    return SeedCarry(prior, policy, jnp.array(False), jnp.array(-1, jnp.int32), jnp.zeros(4, bool),
                     jnp.array(False), empty_transitions(static.n_data), jnp.array(-1, jnp.int32),
                     visits, counts, jnp.zeros(OBS_CARDS, dtype))


def _masked_mean(values, mask):
    n = jnp.maximum(jnp.sum(mask), 1)
    return jnp.sum(jnp.where(mask, values, 0.0), axis=0) / n


TRIM = 0.1  # share cut from each end for the trimmed mean (scipy.stats.trim_mean(., 0.1))


def masked_median_trimmed(values: Array, mask: Array) -> tuple[Array, Array]:
    """Median and 10 % trimmed mean of ``values[mask]`` (0 when the mask is empty). float[T] -> 2 scalars.

    The median is the mean of the two middle order statistics; the trimmed mean drops
    ``floor(0.1 k)`` values from each end of the k selected ones (``scipy.stats.trim_mean``).
    """
    k = jnp.sum(mask).astype(jnp.int32)
    big = jnp.finfo(values.dtype).max
    srt = jnp.sort(jnp.where(mask, values, big))
    lo, hi = jnp.maximum((k - 1) // 2, 0), jnp.maximum(k // 2, 0)
    median = 0.5 * (srt[lo] + srt[hi])
    g = k // 10  # floor(TRIM * k) in integers (TRIM = 0.1)
    idx = jnp.arange(values.shape[0])
    keep = (idx >= g) & (idx < k - g)
    trimmed = jnp.sum(jnp.where(keep, srt, 0.0)) / jnp.maximum(jnp.sum(keep), 1)
    empty = k == 0
    return jnp.where(empty, 0.0, median), jnp.where(empty, 0.0, trimmed)


def floor_invariant(trace: rollout.Trace, alpha) -> dict:
    """Floor-invariant surprise statistics of an epoch (SPEC §7), for D, HA, BT, TVF and |C_U|.

    Over executed steps: ``reject_share`` = share whose test rejects (|C_U|: ``|C_U| >=
    z_{1-alpha/2}``); ``n_impossible`` = count whose observed outcome had model probability 0 before
    any floor (its C_S is set by ``surprise.p_floor``/``v_floor``); ``cs_median`` / ``cs_trimmed`` =
    median / 10 % trimmed mean of C_S (|C_U|) over the other steps. None depends on the floors.
    """
    act = trace.active
    n = jnp.maximum(jnp.sum(act), 1)
    abs_cu = jnp.abs(trace.c_u)
    values = jnp.concatenate([trace.c_s, abs_cu[:, None]], axis=1)  # [T, 5]
    probs = jnp.concatenate([trace.p_obs, trace.p_u_obs[:, None]], axis=1)
    rejects = jnp.concatenate([trace.reject, surprise.reject(abs_cu, alpha)[:, None]], axis=1)
    possible = act[:, None] & (probs > 0)
    med, trim = jax.vmap(masked_median_trimmed, in_axes=(1, 1))(values, possible)
    return dict(
        reject_share=jnp.sum(rejects & act[:, None], axis=0) / n,
        n_impossible=jnp.sum(act[:, None] & (probs <= 0), axis=0).astype(jnp.int32),
        cs_median=med, cs_trimmed=trim, surprisal=mean_surprisal(probs, possible),
    )


def mean_surprisal(probs: Array, possible: Array) -> Array:
    """Mean surprisal ``-log p`` of the observed outcomes over the steps the model thought possible
    (SPEC §7, claim 5). float[T, K] probabilities before any floor, bool[T, K] -> float[K].

    ``surprisal_X = sum_{t possible} -log p_{t,X} / #possible`` (0 without a possible step; the
    impossible ones, p = 0, are counted apart in ``n_impossible``). Neither floor-dependent (no
    floor is applied: p > 0) nor quantised (a mean of continuous values, not a median of them).
    """
    info = -jnp.log(jnp.where(possible, probs, 1.0))
    return jnp.sum(jnp.where(possible, info, 0.0), axis=0) / jnp.maximum(jnp.sum(possible, axis=0), 1)


def policy_actions(policy: ddn_lib.Policy) -> Array:
    """MEU action (flat index sf * 11 + sa) of every state x_t of a :class:`~acslwl_jax.model.ddn.Policy`.
    int32[5, 11, 2, 2]."""
    return policy.action[..., 0] * N_SA + policy.action[..., 1]


def policy_change(new: ddn_lib.Policy, old: ddn_lib.Policy, visited: Array) -> Array:
    """Share of the ``visited`` states (bool[5, 11, 2, 2]) whose MEU action differs between two policies."""
    changed = (policy_actions(new) != policy_actions(old)) & visited
    return jnp.sum(changed) / jnp.maximum(jnp.sum(visited), 1)


def summarise(trace: rollout.Trace, related: Array, alpha=0.05, fence_x=4.5) -> dict:
    """Epoch statistics of one trace (the behavioural and surprise columns of a row)."""
    act = trace.active
    n = jnp.maximum(jnp.sum(act), 1)
    sa = trace.action[:, 1]
    events = trace.latent
    idx = jnp.arange(act.shape[0])
    return dict(
        steps=jnp.sum(act).astype(jnp.int32), reached=jnp.any(trace.reached),
        bumps=jnp.sum(trace.bumped & act).astype(jnp.int32),
        right_share=jnp.sum((sa > SA_STRAIGHT) & act) / n,
        aside_share=jnp.sum((sa != SA_STRAIGHT) & act) / n,
        mean_forward=jnp.sum(jnp.where(act, trace.action[:, 0], 0)) / n,
        n_latent=jnp.sum(events).astype(jnp.int32),
        first_latent_step=jnp.min(jnp.where(events, idx, act.shape[0])).astype(jnp.int32),
        detected=jnp.any(events), related=related,
        reject_at_latent=detection.rejection_counts(trace.reject, events),
        pooled_z=detection.pooled_statistics(trace.s, events),
        n_reject=jnp.sum(trace.reject & act[:, None], axis=0).astype(jnp.int32),
        mean_cs=_masked_mean(trace.c_s, act[:, None]),
        mean_abs_cu=_masked_mean(jnp.abs(trace.c_u), act),
        mean_cu=_masked_mean(trace.c_u, act),
        fence_steps=jnp.sum(act & (trace.pos[:, 0] < fence_x)).astype(jnp.int32),
        **floor_invariant(trace, alpha),
    )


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


class FitOutcome(NamedTuple):
    """What EM at the end of an epoch gives one seed (:func:`fit_epoch`; :func:`no_fit` without EM)."""

    model: ddn_lib.DDN  # the fitted DDN (the current one without EM)
    policy: ddn_lib.Policy  # its MEU decisions
    iterations: Array  # int32: EM iterations (0 without EM)
    loglik: Array  # float: final weighted complete-data log-likelihood (0 without EM)
    marginal_loglik: Array  # float: weighted marginal log-likelihood (0 without EM)
    change: Array  # float: largest CPT change (0 without EM)
    visited_tv: Array  # float: em.visited_tv against the current model (-1 without EM)
    policy_change: Array  # float: share of visited states whose MEU action changed (-1 without EM)
    counts: em.Counts | None  # em.data=posterior: the counts with this fit's joined
    em_visits: Array  # float[5, 11, 2, 2]: transitions per state x_t in the data of the last fit
    visited_tv_either: Array  # float: em.visited_tv(either=True) against the current model (-1 without EM)


def observe_epoch(carry: SeedCarry, key: Array, epoch: Array, params: PhaseParams, static: Static):
    """Steps 1-3 of one seed's epoch: rollout with the carried policy, detection, structure, EM data.

    Returns:
      ``(trace, stats, pending)``: the epoch's trace, its summary columns (a dict of scalars and
      short vectors) and the :class:`Pending` state that :func:`fit_epoch` and
      :func:`finish_epoch` take.
    """
    key_epoch = jax.random.fold_in(key, epoch)
    key_roll, key_em = jax.random.split(key_epoch)
    if static.env_kind == "model_world":
        trace = world.world_rollout(key_roll, carry.model, params.world, params.rollout, static.t_max,
                                    policy=carry.policy)
    else:
        trace = rollout.rollout(key_roll, carry.model, params.rollout, static.t_max, carry.policy)
    related = detection.related_variables(trace.reject, trace.s, trace.latent, params.rollout.alpha,
                                          test=static.test, min_rejections=static.min_rejections,
                                          pooled_critical=params.rollout.pooled_critical)
    fence_x = jnp.mean(params.rollout.env.spike_centres[:, 0])
    stats = summarise(trace, related, params.rollout.alpha, fence_x)
    learning = ~carry.stopped

    # Structure (§5.1.4): the first epoch whose latent events relate a variable adds the HV.
    add = learning & ~carry.hv_on & jnp.any(related)
    hv_on = carry.hv_on | add
    mask = jnp.where(add, related, carry.related)

    new = trace_transitions(trace)
    visits = em.visit_counts(new, carry.model.hv.dtype)
    pending = Pending(key_em, learning, add, hv_on, mask, learning & hv_on, new, visits)
    return trace, stats, pending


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
              params: PhaseParams, static: Static) -> FitOutcome:
    """Step 4 of one seed's epoch, as if EM runs: EM from ``prior`` on ``data`` (:func:`epoch_data`),
    the new policy, and the convergence metrics against the current model (SPEC §5-§6)."""
    mask = pending.mask
    data = widen(data)
    fitted, result = em.fit(pending.key_em, prior, data, mask, mask, params.em, method=static.em_method,
                            init=static.em_init, max_iters=static.em_max_iters,
                            update_hv0=static.em_update_hv0, steps=static.em_steps,
                            learning_rate=static.em_learning_rate, track_objective=False,
                            extra=carry.counts, hv_estimator=static.em_hv_estimator,
                            tying=static.em_tying, tie_steps=static.em_tie_steps)
    dtype = fitted.hv.dtype
    counts = carry.counts
    fit_visits = em.visit_counts(data, dtype).hv  # the states the fit saw (claim 3)
    if static.em_data == "posterior":
        # This fit's counts under its final imputation join the prior of the next fit.
        weights = em.transition_weights(data.utility, data.valid, data.first).astype(dtype)
        fit_counts = em.sufficient_counts(data, weights, result.hv_assign, dtype)
        counts = jax.tree.map(lambda c, f: c + f, carry.counts, fit_counts)
        fit_visits = fit_visits + carry.counts.hv_total
    policy = policy_of(fitted, params, static)
    metrics = convergence_metrics(fitted, policy, carry.model, carry.policy, carry.visits, pending.visits)
    return FitOutcome(
        model=fitted, policy=policy, iterations=result.iterations.astype(jnp.int32),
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
    return FitOutcome(carry.model, carry.policy, jnp.zeros((), jnp.int32), zero, zero, zero,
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
    stopped = carry.stopped | stop_now

    summary = EpochSummary(
        epoch_active=pending.learning, hv_active=carry.hv_on, hv_added=pending.add, em_ran=run_em,
        em_iterations=fit.iterations, em_loglik=fit.loglik, em_marginal_loglik=fit.marginal_loglik,
        cpt_change=fit.change, stopped=stopped, visited_tv=fit.visited_tv, policy_change=fit.policy_change,
        stop_metric=metric, visited_tv_either=fit.visited_tv_either, **stats,
    )
    new_carry = SeedCarry(fit.model, fit.policy, pending.hv_on,
                          jnp.where(pending.add, epoch, carry.detect_epoch).astype(jnp.int32), pending.mask,
                          stopped, data if static.em_data == "cumulative" else carry.data,
                          jnp.where(stop_now, epoch, carry.stop_epoch).astype(jnp.int32), pending.visits,
                          fit.counts, fit.em_visits)
    return new_carry, summary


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
    trace, stats, pending = observe_epoch(carry, key, epoch, params, static)
    data = epoch_data(carry.data, pending.new, epoch, static)
    fit = jax.tree.map(lambda a, b: jnp.where(pending.run_em, a, b),
                       fit_epoch(carry, pending, data, prior, params, static), no_fit(carry))
    new_carry, summary = finish_epoch(carry, pending, data, fit, stats, epoch, params, static)
    return new_carry, summary, trace


def seed_keys(root_seed: int, start: int, stop: int) -> Array:
    """PRNG keys of seeds [start, stop): ``fold_in(PRNGKey(root_seed), i)``. key[n]."""
    root = jax.random.PRNGKey(root_seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(start, stop, dtype=jnp.uint32))


LANES = 32  # seeds per vectorised block; fixed, so a seed's numbers never depend on the batch


def blocked(fn: Callable) -> Callable:
    """Apply a per-seed ``fn`` to ``n`` seeds as ``lax.map`` over blocks of :data:`LANES` vmapped seeds.

    Every seed then runs through the same compiled block whatever ``n`` is, at lane
    ``global_index % LANES`` (chunks start at multiples of LANES), so results are bit-identical for
    any chunk size or device count: XLA's vectorised and scalar code paths (e.g. for ``log``) may
    round differently, and a plain ``vmap`` over ``n`` would let ``n`` choose between them.
    Blocks are also cache-friendlier than one wide vmap. Inputs with leading axis ``n``
    (a multiple of LANES) are mapped; other arguments are broadcast.
    """

    def run(mapped, *shared):
        def block(args):
            return jax.vmap(lambda m: fn(*m, *shared))(args)

        n = jax.tree.leaves(mapped)[0].shape[0]
        if n % LANES:
            raise ValueError(f"the seed axis ({n}) must be a multiple of LANES={LANES}")
        split = jax.tree.map(lambda a: a.reshape((n // LANES, LANES) + a.shape[1:]), mapped)
        out = jax.lax.map(block, split)
        return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)

    return run


def compacted(fn: Callable, flags: Array, mapped, *shared, default):
    """``fn`` for the flagged seeds only, in blocks of :data:`LANES`: the rows of ``default`` elsewhere.

    The flagged seeds (bool[n]) are gathered, in seed order, into ``ceil(sum(flags) / LANES)``
    vmapped blocks (a ``lax.fori_loop`` with that many trips), and each block's rows are written
    back into ``default`` (a pytree of arrays with leading axis n), which is also the loop's state:
    ``fn(current, *mapped, *shared)`` receives a seed's row of it as ``current`` (not yet written,
    so still the default), so the caller can read e.g. the current model from there and the loop
    updates one buffer in place instead of holding a copy. A seed's numbers do not depend on which
    seeds share its block (every lane of a block takes XLA's same vectorised path, and under the
    AVX pin elementwise rounding does not depend on the lane), so the result equals
    ``where(flags, vmap(fn)(default, mapped), default)`` bit for bit, at the cost of the flagged
    seeds only (e.g. EM after most seeds stopped). ``mapped`` leaves have leading axis n;
    ``shared`` are broadcast.

    Returns:
      a pytree like ``default``.
    """
    n = flags.shape[0]
    order = jnp.argsort(~flags, stable=True)  # flagged seeds first, in seed order
    n_blocks = (jnp.sum(flags).astype(jnp.int32) + LANES - 1) // LANES
    order = jnp.concatenate([order, order[:LANES]])  # room for a whole last block (never written)
    valid_sorted = jnp.arange(n + LANES) < jnp.sum(flags)  # the flagged positions of ``order``

    def body(b, out):
        ids = jax.lax.dynamic_slice_in_dim(order, b * LANES, LANES)
        valid = jax.lax.dynamic_slice_in_dim(valid_sorted, b * LANES, LANES)
        args = jax.tree.map(lambda a: a[ids], mapped)
        current = jax.tree.map(lambda o: o[ids], out)
        res = jax.vmap(lambda c, m: fn(c, *m, *shared))(current, args)

        def put(o, c, r):
            v = valid.reshape((LANES,) + (1,) * (r.ndim - 1))
            return o.at[ids].set(jnp.where(v, r, c))

        return jax.tree.map(put, out, current, res)

    return jax.lax.fori_loop(0, n_blocks, body, default)


def make_batched_epoch(static: Static, mesh: jax.sharding.Mesh | None = None, *,
                       prior_per_seed: bool = False, with_trace: bool = True, fresh: bool = False) -> Callable:
    """Jitted epoch over seeds: ``(carry[n], key[n], epoch, params, prior) -> (carry, summary, trace)``.

    Memoised on its (hashable) arguments (:func:`cached_batched_epoch`), so repeated
    :func:`run_phase2` calls in one process (the Python API in a notebook, a benchmark's
    repetitions) reuse one jitted function and its compiled executables instead of tracing and
    compiling the epoch again (~15 s on 2 cores); ``fresh=True`` builds a new one (to time a compile).

    Per seed it computes :func:`epoch_step`: the rollout, detection and summaries run for every
    seed (:func:`blocked`), EM and the new policy only for the seeds that fit this epoch
    (:func:`compacted`), so stopped seeds cost a rollout. ``prior`` is one DDN shared by all seeds,
    or (``prior_per_seed``) a stack with leading axis n. ``with_trace=False`` returns ``None`` for
    the trace (the chunks without traced seeds: no per-step arrays leave the epoch).

    ``n`` must be a multiple of :data:`LANES` (see :func:`blocked`). With a 1-D ``mesh`` (axis
    ``"seeds"``) the seed axis is split over its devices with ``jax.shard_map``: each device runs
    its own blocks, so ``n`` must be a multiple of ``LANES * mesh.size`` and every seed gives the
    same bits as on one device.
    """
    if fresh:
        return _build_batched_epoch(static, mesh, prior_per_seed, with_trace)
    return cached_batched_epoch(static, mesh, prior_per_seed, with_trace)


def _build_batched_epoch(static: Static, mesh: jax.sharding.Mesh | None, prior_per_seed: bool,
                         with_trace: bool) -> Callable:
    """A new jitted epoch (:func:`make_batched_epoch`)."""
    observe = blocked(lambda carry, key, epoch, params: observe_epoch(carry, key, epoch, params, static))

    def fit_one(current, carry, pending, data, prior, params):
        # The seed's current model, policy and counts come from the loop state (see compacted).
        carry = carry._replace(model=current.model, policy=current.policy, counts=current.counts,
                               em_visits=current.em_visits)
        return fit_epoch(carry, pending, data, prior, params, static)

    def fn(carry, keys, epoch, params, prior):
        trace, stats, pending = observe((carry, keys), epoch, params)
        # The EM buffer is updated in place (the carry is donated), not copied through the blocks.
        data = jax.vmap(lambda buf, new: epoch_data(buf, new, epoch, static))(carry.data, pending.new)
        default = jax.vmap(no_fit)(carry)
        rest = carry._replace(model=None, policy=None, counts=None, em_visits=None, data=None)
        if prior_per_seed:
            fit = compacted(fit_one, pending.run_em, (rest, pending, data, prior), params, default=default)
        else:
            fit = compacted(lambda cur, c, p, d, q, prm: fit_one(cur, c, p, d, q, prm), pending.run_em,
                            (rest, pending, data), prior, params, default=default)
        new_carry, summary = jax.vmap(lambda c, p, d, f, st: finish_epoch(c, p, d, f, st, epoch, params, static))(
            carry, pending, data, fit, stats)
        return new_carry, summary, (trace if with_trace else None)

    if mesh is not None:
        from jax.sharding import PartitionSpec as P

        fn = jax.shard_map(fn, mesh=mesh,
                           in_specs=(P("seeds"), P("seeds"), P(), P(), P("seeds") if prior_per_seed else P()),
                           out_specs=P("seeds"), check_vma=False)
    # The carry (a DDN, its policy and the EM data per seed) is donated: the next carry reuses its
    # buffers, so a chunk holds one carry, not two (the caller never reads a carry it passed in).
    return jax.jit(fn, donate_argnums=0)


cached_batched_epoch = functools.lru_cache(maxsize=16)(_build_batched_epoch)
"""The memoised :func:`_build_batched_epoch`: one jitted epoch per (static, mesh, prior_per_seed, with_trace)."""


def seed_mesh() -> jax.sharding.Mesh:
    """A 1-D mesh named ``"seeds"`` over all devices (all hosts' after ``jax.distributed``)."""
    return jax.sharding.Mesh(np.array(jax.devices()), ("seeds",))


def release_host_memory() -> None:
    """Give the heap memory freed by a finished chunk back to the OS (glibc ``malloc_trim``).

    A chunk's host views, CPT shards and XLA buffers are freed when it ends, but glibc keeps freed
    heap pages mapped, so without this the resident set creeps up chunk after chunk (measured: 1.1
    GB resident after a 16,384-seed run, 0.54 GB after the trim). A no-op where glibc is absent.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, musl): nothing to do
        pass


def padded_size(n: int, multiple: int = LANES) -> int:
    """Smallest multiple of ``multiple`` that is >= n."""
    return -(-n // multiple) * multiple


class Phase2Timings(NamedTuple):
    """Host timings of :func:`run_phase2` (seconds; plain Python numbers)."""

    wall_s: float  # the whole chunk and epoch loop
    first_call_s: float  # the first jitted call, compile included
    n_chunks: int
    chunk_size: int  # seeds per jitted call after padding to whole blocks (and devices)
    simulated_seed_steps: int  # n_chunks * chunk_size * max_epochs * t_max (padding lanes included)


class BatchResult(NamedTuple):
    """Host-side (numpy) results of a batch; leading axes (n_seeds, max_epochs)."""

    summary: EpochSummary  # each field [n_seeds, max_epochs, ...]
    final: SeedCarry  # the final carry per seed, [n_seeds, ...] (data, policy and counts are None)
    traces: rollout.Trace  # [n_traced, max_epochs, t_max, ...] of the first trace_seeds seeds
    timings: Phase2Timings | None  # None in the per-chunk results given to a sink
    seed_start: int = 0  # global index of row 0 (``experiment.seed_start``)
    control: EpochSummary | None = None  # experiment.control=no_fence: epoch 0 without the fence, [n_seeds, 1, ...]


def run_phase2(static: Static, params: PhaseParams, batch: BatchSpec, prior: ddn_lib.DDN | None = None,
               priors_per_seed: ddn_lib.DDN | None = None, progress: Callable | None = None,
               sink: Callable | None = None, control_params: PhaseParams | None = None) -> BatchResult:
    """Run phase 2 for seeds ``[seed_start, seed_start + n_seeds)`` (``batch``), in chunks, on the host loop.

    Seed ``i``'s key is ``fold_in(PRNGKey(batch.seed), i)`` with ``i`` the global index, so a
    run split into seed ranges (``experiment.seed_start``) gives the same per-seed rows as one run.

    Args:
      static: the static part (:func:`acslwl_jax.params.phase2_static`).
      params: the numeric parameters (:func:`acslwl_jax.params.phase2_params`; calibrated thresholds
        already applied, see :func:`acslwl_jax.api.calibrate`).
      batch: seeds, root seed, first seed, chunk size, sharding, traced seeds (:func:`acslwl_jax.params.batch`).
      prior: the initial DDN shared by all seeds (exactly one of ``prior`` and ``priors_per_seed``).
      priors_per_seed: per-seed initial DDNs (leading axis n_seeds), e.g. from phase 1.
      progress: optional callable ``progress(done_units, total_units, text)`` for a progress bar.
      sink: optional callable receiving each chunk's results as a :class:`BatchResult` of its seeds
        (``seed_start`` = the chunk's first global seed, ``timings`` None) in seed order; the chunks
        are then not kept (streaming: :class:`acslwl_jax.output.stream.StreamWriter`).
      control_params: optional parameters of the no-fence control (``experiment.control=no_fence``,
        :func:`acslwl_jax.params.control_params`): each chunk's seeds also play epoch 0 with them
        (same keys, same initial carry); the result's ``control`` holds those rows.

    Returns:
      a :class:`BatchResult` of numpy arrays; with ``sink``, only its ``timings`` (the other
      fields are None).
    """
    if (prior is None) == (priors_per_seed is None):
        raise ValueError("run_phase2 needs exactly one of prior and priors_per_seed (the initial DDN "
                         "is chosen by acslwl_jax.api)")
    n_seeds = batch.n_seeds
    mesh = seed_mesh() if batch.shard and jax.device_count() > 1 else None
    with_control = control_params is not None
    n_dev = 1 if mesh is None else mesh.size
    chunk = padded_size(batch.chunk_size or (n_seeds + batch.seed_start % LANES),
                        LANES * n_dev)
    n_traced = min(batch.trace_seeds, n_seeds)
    shared_prior = priors_per_seed is None
    # Chunks holding traced seeds return the epoch's trace; the others do not (no per-step arrays).
    batched = make_batched_epoch(static, mesh, prior_per_seed=not shared_prior, with_trace=False)
    batched_traced = (make_batched_epoch(static, mesh, prior_per_seed=not shared_prior, with_trace=True)
                      if n_traced else batched)
    if mesh is not None:
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        params = jax.device_put(params, NamedSharding(mesh, P()))
        if with_control:
            control_params = jax.device_put(control_params, NamedSharding(mesh, P()))
        put = lambda tree: jax.device_put(tree, NamedSharding(mesh, P("seeds")))  # noqa: E731
        put_shared = lambda tree: jax.device_put(tree, NamedSharding(mesh, P()))  # noqa: E731
    else:
        put = put_shared = lambda tree: tree  # noqa: E731
    w = params.rollout.utility
    if shared_prior:
        # One prior for all seeds (EM's prior is an argument of the epoch, not per-seed state) and
        # its policy, computed once.
        prior_policy = jax.jit(lambda q, prm: policy_of(q, prm, static))(prior, params)
        prior_arg = put_shared(prior)
        # Built inside jit: every leaf its own buffer (the carry is donated to the epoch).
        init_chunk = jax.jit(jax.vmap(lambda _: init_carry(prior, static, w, prior_policy)))
    else:
        init_chunk = jax.jit(jax.vmap(lambda q: init_carry(q, static, w, policy_of(q, params, static))))

    # Global seed indices: the run holds [start, start + n_seeds). Blocks of LANES seeds must start
    # at multiples of LANES (a seed's lane is its global index % LANES, see ``blocked``), so the
    # chunks start at ``base`` = start rounded down and the ``pre`` < LANES seeds before ``start``
    # are simulated and dropped: a shard's rows are bit-identical to the same seeds of one run.
    start = batch.seed_start
    base = start - start % LANES
    pre = start - base
    total = pre + n_seeds  # local indices [0, total) = global [base, start + n_seeds)

    summaries, finals, traces, controls = [], [], [], []
    compile_s, t0 = None, time.perf_counter()
    n_chunks = -(-total // chunk)
    total_units = n_chunks * static.max_epochs
    for c in range(n_chunks):
        # The last chunk is padded to the chunk size (seeds past the run are simulated and dropped),
        # so every chunk reuses the one compiled function. Rows kept: local [a, b) of the chunk.
        lo, hi = c * chunk, min((c + 1) * chunk, total)
        a, b = max(pre - lo, 0), hi - lo
        keys = seed_keys(batch.seed, base + lo, base + lo + chunk)
        if not shared_prior:
            idx = np.clip(np.arange(lo, lo + chunk) - pre, 0, n_seeds - 1)
            chunk_prior = put(jax.tree.map(lambda a, idx=idx: a[idx], priors_per_seed))
            prior_arg = chunk_prior
            new_carry = lambda q=chunk_prior: put(init_chunk(q))  # noqa: E731
        else:
            new_carry = lambda: put(init_chunk(jnp.arange(chunk)))  # noqa: E731
        keys = put(keys)
        # Traced seeds: the run's first n_traced, local [pre, pre + n_traced).
        ta, tb = a, min(pre + n_traced, hi) - lo
        epoch_fn = batched_traced if tb > ta else batched
        chunk_control = None
        if with_control:
            # Epoch 0 of the same seeds (same keys, same initial carry) without the fence, first: the
            # jitted epoch consumes (donates) its carry, so the control gets its own initial carry and
            # the chunk never holds two.
            t_call = time.perf_counter()
            _, ctrl, _ = epoch_fn(new_carry(), keys, jnp.asarray(0, jnp.int32), control_params, prior_arg)
            chunk_control = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b, None], ctrl))
            del ctrl, _
            if compile_s is None:
                compile_s = time.perf_counter() - t_call
        carry = new_carry()
        per_epoch, trace_epochs = [], []
        for e in range(static.max_epochs):
            t_call = time.perf_counter()
            carry, summary, trace = epoch_fn(carry, keys, jnp.asarray(e, jnp.int32), params, prior_arg)
            summary = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b], summary))
            if compile_s is None:
                compile_s = time.perf_counter() - t_call
            per_epoch.append(summary)
            if tb > ta:
                trace_epochs.append(jax.device_get(jax.tree.map(lambda x, a=ta, b=tb: x[a:b], trace)))
            if progress is not None:
                progress(c * static.max_epochs + e + 1, total_units,
                         f"seeds {base + lo + a}-{base + hi - 1} epoch {e + 1}/{static.max_epochs}")
        chunk_summary = jax.tree.map(lambda *x: np.stack(x, axis=1), *per_epoch)
        # The final carry without the data buffer, the policy and the posterior counts.
        chunk_final = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b],
                                                  carry._replace(data=None, policy=None, counts=None)))
        chunk_trace = jax.tree.map(lambda *x: np.stack(x, axis=1), *trace_epochs) if trace_epochs else None
        del carry, per_epoch, trace_epochs, trace, summary
        if not shared_prior:
            del chunk_prior, prior_arg
        if sink is not None:
            sink(BatchResult(chunk_summary, chunk_final, chunk_trace, None, base + lo + a, chunk_control))
            # On CPU the host arrays are views of the device buffers: drop them before the next
            # chunk allocates its carry.
            del chunk_summary, chunk_final, chunk_trace, chunk_control
            release_host_memory()
            continue
        summaries.append(chunk_summary)
        finals.append(chunk_final)
        if chunk_trace is not None:
            traces.append(chunk_trace)
        if chunk_control is not None:
            controls.append(chunk_control)
    wall = time.perf_counter() - t0
    if sink is None:
        summary = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *summaries)
        final = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *finals)
        trace = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *traces) if traces else None
    else:
        summary = final = trace = None
    timings = Phase2Timings(wall_s=wall, first_call_s=compile_s or 0.0, n_chunks=n_chunks, chunk_size=chunk,
                            simulated_seed_steps=n_chunks * chunk * static.max_epochs * static.t_max)
    control = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *controls) if controls else None
    return BatchResult(summary, final, trace, timings, start, control)
