"""Calibrated detection (``surprise.calibration = model_world``): thresholds set by Monte Carlo.

The latent-event rule of SPEC §4 (``C_U < 0`` and ``IP_HV >= 1 - alpha/2``) tests every step at
level alpha/2, so over an epoch of up to ``t_max`` steps the chance of at least one latent event is
far above alpha even when the agent's model is exactly right, and the per-step tests of the
observation variables are anti-conservative in binary cells (docs/validity.md). Calibration makes
the *epoch-level* false-detection rate alpha under the agent's own model:

1. the **model world** without latent (``env.kind = model_world``, truth = the agent's initial DDN,
   no L) is run for ``surprise.calibration_seeds`` seeds, one epoch each, with the agent's policy
   (MEU under the same DDN and utility): every surprise statistic then has its H0 distribution;
2. per seed i, ``M_i = max {-C_U,t : C_U,t < 0, t active}`` (0 if no step has C_U < 0). Since
   ``IP_HV = Phi(|C_U|)`` when ``C_U < 0`` (eq:probability_influence_HV), the latent-event rule
   ``IP_HV >= threshold`` is ``-C_U >= c* = Phi^{-1}(threshold)``, and an epoch detects iff
   ``M_i >= c*``. The calibrated c* is the smallest value with

       #{i : M_i >= c*} / n  nearest to alpha        (an upper (1 - alpha) quantile of M)

   (:func:`upper_threshold`: M is discrete, so the size is the atom boundary nearest to alpha),
   kept >= z_{1-alpha/2} (never below SPEC's per-step threshold: calibration only removes false
   alarms). The rule is
   applied on ``C_U`` (``RolloutParams.cu_critical``) because in float32 IP_HV rounds to 1 for
   ``|C_U| > 5.4``; the equivalent threshold ``Phi(c*)`` is reported in float64;
3. per observation variable X, the critical value ``c_X`` of the per-step test is the value whose
   share of active H0 steps with ``C_S,X >= c_X`` is nearest to alpha (never below
   ``z_{1-alpha/2}``), and the critical value of the pooled test is the same upper quantile of
   ``|Z_X|`` computed over the active steps of each calibration epoch.

The outcome distributions are discrete, so the realised sizes (reported in :class:`Calibration`)
are the atom boundaries nearest to alpha, not alpha itself (a randomised test at the atom would
hit alpha exactly; the engine does not randomise its decisions).
The calibration keys are ``fold_in(PRNGKey(experiment.seed + CALIBRATION_SALT), i)``: disjoint from
the run's own seeds for every ``experiment.seed`` below the salt.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import norm as scipy_norm

from acslwl_jax.engine import rollout as rollout_lib
from acslwl_jax.engine.worlds import model_world as world_lib
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import surprise

CALIBRATION_SALT = 1_000_003  # calibration keys come from experiment.seed + this (a separate stream)


class Calibration(NamedTuple):
    """Calibrated thresholds and their realised sizes on the calibration seeds (host side)."""

    detect_threshold: float  # the equivalent IP_HV threshold Phi(cu_critical), float64
    cu_critical: float  # a latent event is C_U <= -cu_critical
    critical: np.ndarray  # float[4]: per-step critical values of C_S (D, HA, BT, TVF)
    pooled_critical: np.ndarray  # float[4]: critical values of |Z_X| (pooled test)
    n_seeds: int  # calibration seeds
    alpha: float
    epoch_size: float  # share of calibration epochs with a latent event at detect_threshold
    epoch_size_uncalibrated: float  # the same at SPEC's threshold 1 - alpha/2
    step_size: np.ndarray  # float[4]: share of H0 steps whose per-step test rejects at critical
    step_size_uncalibrated: np.ndarray  # float[4]: the same at z_{1-alpha/2}

    def as_dict(self) -> dict:
        """JSON-able form (for run.json)."""
        out = self._asdict()
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


def upper_threshold(values: np.ndarray, alpha: float, floor: float):
    """The float32 threshold ``c >= floor`` whose H0 size ``mean(values >= c)`` is nearest to alpha.

    The statistics are discrete (atoms: many seeds share one value), so no threshold need give
    size alpha exactly. The candidates are ``floor`` and the next float above each distinct value
    ``>= floor``; the chosen one minimises ``|log(size / alpha)|`` (ties: the smaller size), so the
    realised size lies within a factor of the nearest atom boundary of alpha, above or below it.

    Args:
      values: float[n] H0 draws of a statistic (float32 values compare as the engine does).
      alpha: the target size; floor: the smallest allowed threshold.
    Returns:
      ``(threshold, size)`` as Python floats.
    """
    v = np.asarray(values, np.float32).reshape(-1)
    if v.size == 0:
        return float(np.float32(floor)), 0.0
    floor32 = np.float32(floor)
    distinct = np.unique(v[v >= floor32])
    cands = np.concatenate([[floor32], np.nextafter(distinct, np.float32(np.inf))]).astype(np.float32)
    sizes = np.array([np.mean(v >= c) for c in cands])
    tiny = 0.5 / v.size  # a size of 0 counts as half a seed
    score = np.abs(np.log(np.maximum(sizes, tiny) / alpha))
    best = min(range(cands.size), key=lambda i: (round(float(score[i]), 12), sizes[i]))
    return float(cands[best]), float(sizes[best])


def _h0_traces(prior: ddn_lib.DDN, params: rollout_lib.RolloutParams, start_x, t_max: int, n: int,
               root_seed: int, policy: ddn_lib.Policy | None = None):
    """One model-world epoch (truth = prior, no latent) for n seeds; the traces, as NumPy. ``policy``:
    the agent's policy table (None: MEU)."""
    truth = world_lib.make_truth(prior, np.zeros(4, bool), np.zeros(4, bool), 0.0, 0.0)
    wp = world_lib.WorldParams(truth=truth, start_x=jnp.asarray(start_x, jnp.int32))
    root = jax.random.PRNGKey(root_seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(n, dtype=jnp.uint32))
    world = world_lib.ModelWorld()
    fn = jax.jit(jax.vmap(lambda k, pol: rollout_lib.rollout(k, world, wp, prior, params, t_max, policy=pol),
                          in_axes=(0, None)))
    trace = fn(keys, policy)
    keep = ("c_u", "ip_hv", "c_s", "s", "active")
    return {name: np.asarray(getattr(trace, name)) for name in keep}


def calibrate_thresholds(prior: ddn_lib.DDN, params: rollout_lib.RolloutParams, start_x, t_max: int,
                         n_seeds: int, root_seed: int, policy: ddn_lib.Policy | None = None) -> Calibration:
    """Calibrate the latent-event threshold and the critical values (see the module docstring).

    Args:
      prior: the agent's initial DDN (also the model world's truth).
      params: rollout parameters of the run (alpha, floors, utility weights).
      start_x: int32[4] start observation of the model world.
      t_max: steps per epoch (static); n_seeds: calibration seeds; root_seed: their root seed.
      policy: the agent's policy table of ``prior`` (``agent.horizon > 1``); None: MEU.
    Returns:
      a :class:`Calibration`.
    """
    alpha = float(params.alpha)
    base = params._replace(critical=None, pooled_critical=None, cu_critical=None)
    tr = _h0_traces(prior, base, start_x, t_max, n_seeds, root_seed, policy)
    active = tr["active"]
    neg = (tr["c_u"] < 0) & active
    m = np.where(neg, -tr["c_u"], np.float32(0.0)).max(axis=1)  # float[n]
    z = float(surprise.z_critical(alpha))
    cu_crit, size = upper_threshold(m, alpha, z)
    spec_ip = np.where(neg, tr["ip_hv"], np.float32(0.0)).max(axis=1)
    cs = tr["c_s"][active]  # (n_active_steps, 4)
    crit, step_size = [], []
    for k in range(4):
        c, sz = upper_threshold(cs[:, k], alpha, z)
        crit.append(c)
        step_size.append(sz)
    n_act = np.maximum(active.sum(axis=1), 1)
    zpool = np.abs((tr["s"] * active[..., None]).sum(axis=1) / np.sqrt(n_act)[:, None])  # (n, 4)
    pooled = [upper_threshold(zpool[:, k], alpha, z)[0] for k in range(4)]
    return Calibration(
        detect_threshold=float(scipy_norm.cdf(cu_crit)), cu_critical=cu_crit, critical=np.asarray(crit),
        pooled_critical=np.asarray(pooled),
        n_seeds=int(n_seeds), alpha=alpha, epoch_size=size,
        epoch_size_uncalibrated=float(np.mean(spec_ip >= np.float32(1.0 - alpha / 2.0))),
        step_size=np.asarray(step_size),
        step_size_uncalibrated=np.mean(cs >= np.float32(z), axis=0) if cs.size else np.zeros(4),
    )


def apply(params: rollout_lib.RolloutParams, calib: Calibration) -> rollout_lib.RolloutParams:
    """Rollout parameters with the calibrated thresholds."""
    f = jnp.asarray
    return params._replace(cu_critical=f(calib.cu_critical, float),
                           critical=f(calib.critical, float), pooled_critical=f(calib.pooled_critical, float))


__all__ = ["Calibration", "calibrate_thresholds", "apply", "upper_threshold", "CALIBRATION_SALT"]
