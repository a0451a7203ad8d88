"""The summary row of one seed's epoch (SPEC §7): behaviour, detection and surprise statistics of
its per-step record, each a scalar or a short vector per seed (the columns of ``seeds.parquet``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from acslwl_jax.engine import rollout
from acslwl_jax.model import detection, surprise
from acslwl_jax.types import Array
from acslwl_jax.vocab import SA_STRAIGHT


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


def summarise(trace: rollout.Trace, rec: rollout.Record, related: Array, alpha=0.05) -> dict:
    """Epoch statistics of one trace and its record's counts (the behavioural and surprise columns of a row)."""
    act = trace.active
    n = jnp.maximum(jnp.sum(act), 1)
    sa = trace.action[:, 1]
    events = trace.latent
    idx = jnp.arange(act.shape[0])
    return dict(
        steps=rec.n_active, reached=rec.done, bumps=rec.bumps,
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
        fence_steps=rec.fence_steps,
        **floor_invariant(trace, alpha),
    )
