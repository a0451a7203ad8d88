"""Model-world runs (``env.kind=model_world``) scored against the known truth (SPEC §7).

In the model world (``engine/worlds/model_world.py``) the next observation is sampled from a known DDN, the
world's truth, with an injected binary latent L (``world.*``): its children (= parents) and its
table ``P(L=1 | x_t)`` are known, and with ``world.effect = 0`` there is no latent at all. The detour
claims (bumps, the fence, {BT, D}) do not apply there; instead :func:`evaluate` scores how well the
run recovers the truth, as records shaped like the claims' (``{id, name, verdict, statistic, lo, hi,
n, measure, after}``, ``summary.json["recovery"]``; ``summary.json["claims"]`` is then empty):

* ``size`` (only without a latent): the epoch-0 detection rate is a false-detection rate; holds when
  its Wilson upper bound is <= :data:`acslwl_jax.output.claims.SPECIFICITY_MAX` (the ideal is alpha).
* ``power`` (only with a latent): the epoch-0 detection rate; holds when its Wilson lower bound is > 0.5.
* ``related_set``: the share of seeds whose final structure (HV parents = children) is exactly the
  truth's children (the empty set without a latent: no HV added); holds when its Wilson lower bound
  is > 0.5.
* ``hv_table`` (only with a latent): over the seeds with the true structure, the per-seed
  visit-weighted mean ``|P(HV=1 | x) - P(L=1 | x)|`` over the states x of the last fit's data
  (:func:`hv_table_error`), against the same error of the uninformed table (0.5 everywhere): holds
  when the paired mean difference (learned - uninformed) has a 95 % upper bound below 0. Statistic:
  the mean learned error.

A record that does not apply to the world (power without a latent, size and hv_table with one) is
``undetermined`` with the reason in ``measure``; the rules of :func:`acslwl_jax.output.claims.decide`
apply to the others.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import pandas as pd

from acslwl_jax.output import claims as claims_lib
from acslwl_jax.output import stats
from acslwl_jax.vocab import OBS_NAMES

NAMES = {
    "size": "no latent variable detected where the world has none (detection size)",
    "power": "the world's latent variable is detected in epoch 0 (detection power)",
    "related_set": "the final structure is the world's latent's children",
    "hv_table": "the learned P(HV=1 | x) is closer to the world's P(L=1 | x) than the uninformed 0.5",
}


class WorldTruth(NamedTuple):
    """What the model world knows (host side, numpy): :func:`from_world` builds it."""

    children: np.ndarray  # bool[4]: L's children (= parents) over (D, HA, BT, TVF); all False: no latent
    hv: np.ndarray  # float[5, 11, 2, 2]: P(L=1 | x_t) (all 0 without a latent)
    alpha: float  # the run's surprise.alpha (the ideal detection size)

    @property
    def has_latent(self) -> bool:
        return bool(np.any(self.children))

    def related_name(self) -> str:
        names = [v for v, m in zip(OBS_NAMES, self.children, strict=True) if m]
        return "+".join(names) if names else "none"


def from_world(world, alpha: float) -> WorldTruth:
    """The :class:`WorldTruth` of an :class:`acslwl_jax.engine.worlds.model_world.WorldParams`."""
    truth = world.truth
    return WorldTruth(np.asarray(truth.children, bool), np.asarray(truth.hv, np.float64), float(alpha))


def hv_table_error(hv: np.ndarray, hv_visits: np.ndarray, truth_hv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per seed: the visit-weighted mean ``|hv - truth_hv|`` over the states the last fit's data visited,
    and the same for the uninformed table ``0.5``.

    ``err_i = sum_x v_i(x) |P_i(HV=1 | x) - P(L=1 | x)| / sum_x v_i(x)`` with ``v_i = hv_visits[i]``.

    Args:
      hv: float[n, 5, 11, 2, 2]; hv_visits: float[n, 5, 11, 2, 2]; truth_hv: float[5, 11, 2, 2].
    Returns:
      ``(learned, uninformed)``, float[n] each, nan for a seed whose last fit saw no state.
    """
    w = np.asarray(hv_visits, np.float64).reshape(len(hv_visits), -1)
    t = np.asarray(truth_hv, np.float64).reshape(1, -1)
    den = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        learned = (w * np.abs(np.asarray(hv, np.float64).reshape(len(hv), -1) - t)).sum(axis=1) / den
        uninformed = (w * np.abs(0.5 - t)).sum(axis=1) / den
    bad = den <= 0
    return np.where(bad, np.nan, learned), np.where(bad, np.nan, uninformed)


@dataclasses.dataclass(frozen=True)
class Recovery:
    """One recovery record (the fields of :class:`acslwl_jax.output.claims.Claim`, ``id`` a name)."""

    id: str
    name: str
    verdict: str
    statistic: float | None
    lo: float | None
    hi: float | None
    n: int
    measure: str
    after: str = claims_lib.FINAL

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _record(rid: str, ok, statistic=None, lo=None, hi=None, n: int = 0, measure: str = "") -> Recovery:
    verdict, why = claims_lib.decide(ok, lo, hi, int(n))
    if why:
        measure = f"{measure}; undetermined: {why}"
    num = claims_lib._num
    return Recovery(rid, NAMES[rid], verdict, num(statistic), num(lo), num(hi), int(n), measure)


def _rate_record(rid: str, mask, test, measure: str) -> Recovery:
    r = stats.rate(mask)
    if r["n"] == 0:
        return _record(rid, None, measure=measure + "; no data")
    return _record(rid, bool(test(r)), r["rate"], r["lo"], r["hi"], r["n"], measure)


def evaluate(seeds: pd.DataFrame, structure: np.ndarray, truth: WorldTruth,
             hv_error: tuple[np.ndarray, np.ndarray] | None) -> list[Recovery]:
    """Score a model-world run against its truth (see the module docstring).

    Args:
      seeds: the seeds table (``epoch``, ``detected``).
      structure: bool[n_seeds, 4], the final HV parents (= children).
      truth: the world's :class:`WorldTruth`.
      hv_error: ``(learned, uninformed)`` per seed from :func:`hv_table_error`, or None (not scored).
    Returns:
      the records ``size``, ``power``, ``related_set``, ``hv_table``.
    """
    detected0 = seeds["detected"].to_numpy()[seeds["epoch"].to_numpy() == 0]
    s = np.asarray(structure, bool)
    exact = np.all(s == truth.children[None, :], axis=1)
    rate_text = "share of seeds with a latent event in epoch 0 (Wilson 95 %)"
    if truth.has_latent:
        size = _record("size", None, measure=f"{rate_text}; not applicable: the world has a latent "
                                             f"({truth.related_name()})")
        power = _rate_record("power", detected0, lambda r: r["lo"] > 0.5, rate_text + "; holds when lo > 0.5")
    else:
        size = _rate_record("size", detected0, lambda r: r["hi"] <= claims_lib.SPECIFICITY_MAX,
                            f"{rate_text}, a false-detection rate (ideal: alpha = {truth.alpha:g}); holds when "
                            f"hi <= {claims_lib.SPECIFICITY_MAX:g}")
        power = _record("power", None, measure=f"{rate_text}; not applicable: the world has no latent")
    related = _rate_record("related_set", exact, lambda r: r["lo"] > 0.5,
                           f"share of seeds whose final structure is exactly {truth.related_name()} (Wilson 95 %)")
    text = ("mean over the seeds with the true structure of the visit-weighted |P(HV=1|x) - P(L=1|x)| over the "
            "states of the last fit's data (Student-t 95 %); holds when the paired mean difference against "
            "the uninformed 0.5 table has hi < 0")
    if not truth.has_latent:
        table = _record("hv_table", None, measure=text + "; not applicable: the world has no latent")
    elif hv_error is None:
        table = _record("hv_table", None, measure=text + "; no hv_visits")
    else:
        learned, uninformed = (np.asarray(a, np.float64)[exact] for a in hv_error)
        m = stats.mean_interval(learned)
        d = stats.mean_interval(stats.paired_differences(uninformed, learned, claims_lib.ROUND_OFF))
        base = stats.mean_interval(uninformed)
        text += (f"; uninformed {base['value']:.3g}, learned - uninformed {d['value']:+.3g} "
                 f"[{d['lo']:+.3g}, {d['hi']:+.3g}]")
        ok = None if d["n"] == 0 else bool(d["hi"] < 0)
        verdict_d, why = claims_lib.decide(True, d["lo"], d["hi"], d["n"])
        if verdict_d == claims_lib.UNDETERMINED:
            ok = None
            text += f"; undetermined: the difference has {why}"
        table = _record("hv_table", ok, m["value"], m["lo"], m["hi"], m["n"], text)
    return [size, power, related, table]


def as_records(records: list[Recovery]) -> list[dict]:
    """The records as JSON-able dicts (``summary.json["recovery"]``)."""
    return [r.as_dict() for r in records]


def truth_record(truth: WorldTruth) -> dict:
    """``summary.json["world_truth"]``: what the recovery is scored against (:func:`from_record`
    reads it back, e.g. to merge seed-range shards)."""
    return {"related_set": truth.related_name(), "has_latent": truth.has_latent,
            "children": [bool(c) for c in truth.children], "alpha": truth.alpha,
            "hv_support": int(np.count_nonzero(truth.hv > 0)), "hv": np.asarray(truth.hv).tolist()}


def from_record(record: dict) -> WorldTruth:
    """The :class:`WorldTruth` of a ``summary.json["world_truth"]`` record."""
    return WorldTruth(np.asarray(record["children"], bool), np.asarray(record["hv"], np.float64),
                      float(record["alpha"]))


def recovery_columns(records: list[dict]) -> dict:
    """Flat ``recovery_<id>_verdict``, ``_stat``, ``_lo``, ``_hi`` columns of one run (aggregate table)."""
    out: dict = {}
    for r in records:
        out[f"recovery_{r['id']}_verdict"] = r["verdict"]
        for key, name in (("statistic", "stat"), ("lo", "lo"), ("hi", "hi")):
            v = r.get(key)
            out[f"recovery_{r['id']}_{name}"] = float("nan") if v is None else float(v)
    return out
