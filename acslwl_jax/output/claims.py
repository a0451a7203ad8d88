"""The paper's claims as verdicts of any run (SPEC §7, revised; thresholds below).

Every run scores the eight claims of SPEC §7 from its own tables. :func:`evaluate` returns one
:class:`Claim` per claim, ``{id, name, verdict, statistic, lo, hi, n, measure, after}``, with ``verdict``
one of ``holds | fails | undetermined``. ``summary.json["claims"]`` is this list scored on the
**final** model (``after = "final"``), ``summary.json["claims_first"]`` the same list scored at the
first epoch with the hidden variable (``after = "first"``, a transient, reported apart), and
``summary.json["claims_last"]`` the same list scored at the run's last epoch for every seed
(``after = "last"``, the check of the stopping epoch's selection below); the aggregate table has
``claim<id>_verdict/_stat/_lo/_hi`` (final), ``claim<id>_first_verdict`` and ``claim<id>_last_verdict``
columns; ``scripts/`` and the notebooks print them; none of them keeps verdict logic of its own.

*Before* is epoch 0 (the initial DDN, no hidden variable). *After* (:func:`after_epochs`) is, with
``after="final"``, each seed's final epoch: its convergence epoch ``stop_epoch`` (``experiment.stop``),
or the last epoch when it never converged; with ``after="first"``, ``detect_epoch + 1``; with
``after="last"``, the run's last epoch ``max_epochs - 1`` for every seed. Claims 5-7
pair the two over the seeds that have both (a hidden variable in the after epoch). Claims 0-4 do not
depend on *after*: 0 and 1 read epoch 0, 2-4 the final structure and CPTs (only the final model's
CPTs are kept, so ``claims_first`` repeats them). Rates carry Wilson 95 % intervals
(``stats.rate``), means Student-t 95 % intervals, medians order-statistic 95 % intervals; a paired
difference below :data:`ROUND_OFF` in absolute value is float round-off and counts as 0.

*Why ``claims_last``* (a choice where SPEC §7 is silent, docs/model-choices.md): the convergence
epoch is chosen by the stop rule, and the rule fires after an epoch whose data left the policy
unchanged, which is more likely after an epoch that met the fence little. So the convergence epoch
is a *selected* episode of the final model, not a fresh one. A converged seed keeps playing its final
model, frozen, until ``max_epochs`` on fresh keys; its last epoch is an unselected episode of that
model (for a seed that never converged, the last epoch played). ``convergence()["stop_selection"]``
measures the gap (the replays' bumps and reach minus the convergence epoch's, paired); where it is
not 0, read ``claims_last`` beside ``claims``.

0. specificity: the no-fence control (``experiment.control=no_fence``: same seeds, no fence, one
   epoch) detects a latent variable in at most 10 % of the seeds: Wilson upper bound of the
   control's detection rate <= :data:`SPECIFICITY_MAX` (the ideal rate is alpha). Statistic: that rate.
1. detection in epoch 0: Wilson lower bound of the epoch-0 detection rate > 0.5.
2. related variables exactly {BT, D}: Wilson lower bound of the share of seeds whose final
   structure (HV parents = children) is exactly {D, BT} > 0.5.
3. learned P(HV=1 | BT=1, D=d) > 0.5 for d = 1 and d = 2 in more than half of the {D, BT} seeds
   (Wilson lower bound of each share > 0.5); *undetermined* when fewer than :data:`MIN_SUBPOPULATION`
   seeds, or fewer than :data:`MIN_SUBPOPULATION_SHARE` of the seeds, have that structure. Cells the
   last fit's data never visited must be exactly 0.5: an implementation check
   (:func:`check_unvisited_cells`) that raises :class:`ImplementationCheckError`, not part of the
   verdict. Statistic: the smaller of the two shares.
4. the action-marginalised (uniform over the 55 actions) difference
   ``P(BT'=1 | HV=1, BT=b) - P(BT'=1 | HV=0, BT=b)`` per seed with BT in the structure: for b = 0 and
   b = 1 the 95 % interval of the median difference lies above :data:`BT_EFFECT` (the paper's
   differences are 0.09 and 0.38). Statistic: the median of the b with the smaller lower bound.
5. the BT, D and utility surprises drop after learning, judged by ``surprisal_<X>`` (mean ``-log p``
   of the observed outcome over the steps the model thought possible: neither floor-dependent nor
   quantised) with ``n_impossible_<X>`` apart: for each of BT, D and CU the paired mean difference
   (after - before) has a 95 % upper bound below 0, the mean drop is at least :data:`RELATIVE_DROP`
   of the before mean, and the count of impossible outcomes does not rise (upper bound of its paired
   mean difference <= 0). Pairs where an epoch has no possible step (no surprisal) are left out.
   Statistic: the mean difference of the variable with the smallest relative drop.
6. fewer bumps and the fence passed sooner: the paired mean differences (after - before) of
   ``bumps`` and of ``fence_steps`` (steps spent left of the fence) both have a 95 % upper bound
   below 0. Statistic: the mean difference of the bumps.
7. the target is reached before and after: Wilson lower bounds of the reach rate in epoch 0 and in
   the after epoch both > 0.5. Statistic: the smaller rate.

Every verdict with n = 0, without a finite interval, or with a degenerate interval (lo = hi) while
n > 1, is *undetermined* (:func:`decide`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np
import pandas as pd

from acslwl_jax.output import stats

HOLDS, FAILS, UNDETERMINED = "holds", "fails", "undetermined"
VERDICTS = (HOLDS, FAILS, UNDETERMINED)
# which epoch is "after": summary.json["claims"], ["claims_first"], ["claims_last"]
FINAL, FIRST, LAST = "final", "first", "last"
AFTER = (FINAL, FIRST, LAST)
SUMMARY_KEYS = {FINAL: "claims", FIRST: "claims_first", LAST: "claims_last"}
HALF_TOL = 1e-6  # |P - 0.5| below this counts as exactly 0.5 (float32 round-off)
ROUND_OFF = 1e-5  # |paired difference| below this is float round-off: a tie (SPEC §7)
SPECIFICITY_MAX = 0.10  # claim 0: Wilson upper bound of the no-fence detection rate
MIN_SUBPOPULATION = 100  # claim 3: fewer {BT, D} seeds than this: undetermined
MIN_SUBPOPULATION_SHARE = 0.10  # claim 3: a smaller share of the seeds with {BT, D}: undetermined
BT_EFFECT = 0.05  # claim 4: the median difference's interval must lie above this
RELATIVE_DROP = 0.10  # claim 5: the mean surprisal drop must be at least this share of the before mean
#: The value each claim's statistic is judged against (its interval's side of it decides; claim 5 also
#: needs the relative drop and the impossible counts, claim 6 the fence steps).
THRESHOLDS = {0: SPECIFICITY_MAX, 1: 0.5, 2: 0.5, 3: 0.5, 4: BT_EFFECT, 5: 0.0, 6: 0.0, 7: 0.5}

NAMES = {
    0: "specificity: no latent variable detected without the fence",
    1: "a latent variable is detected in epoch 0",
    2: "the related variables are exactly {BT, D}",
    3: "P(HV=1 | BT=1, D=d) > 0.5 for d = 1, 2 among the {BT, D} seeds",
    4: "marginal P(BT'=1 | HV=1, BT=b) - P(BT'=1 | HV=0, BT=b) > 0.05 for b = 0, 1",
    5: "BT, D and utility surprisals drop after learning (paired, not quantised)",
    6: "fewer bumps and the fence passed sooner after learning",
    7: "the target is reached before and after learning",
}
CLAIM5_TARGETS = ("BT", "D", "CU")
CLAIM5_COLUMNS = tuple(f"surprisal_{v}" for v in CLAIM5_TARGETS)


class ImplementationCheckError(RuntimeError):
    """A fact that holds by construction does not: the engine is wrong (not a verdict)."""


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim's verdict: the statistic it rests on, its 95 % interval, the seeds behind it and
    which epoch was *after* (``"final"`` or ``"first"``)."""

    id: int
    name: str
    verdict: str  # holds | fails | undetermined
    statistic: float | None
    lo: float | None
    hi: float | None
    n: int
    measure: str  # what the statistic is
    after: str = FINAL  # final | first

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def decide(ok: bool | None, lo, hi, n: int) -> tuple[str, str]:
    """The verdict of a test result ``ok`` on a statistic with interval ``[lo, hi]`` over ``n`` seeds:
    ``(verdict, why)``. Undetermined (SPEC §7) when ``ok`` is None, ``n == 0``, the interval is not
    finite, or it is degenerate (``lo == hi``) while ``n > 1``; ``why`` says which (else "")."""
    lo, hi = _num(lo), _num(hi)
    if ok is None:
        return UNDETERMINED, ""
    if n == 0:
        return UNDETERMINED, "no data"
    if lo is None or hi is None:
        return UNDETERMINED, "no finite interval"
    if n > 1 and lo == hi:
        return UNDETERMINED, "degenerate interval (lo = hi)"
    return (HOLDS if ok else FAILS), ""


def _claim(cid: int, ok: bool | None, statistic=None, lo=None, hi=None, n: int = 0, measure: str = "",
           after: str = FINAL, name: str | None = None) -> Claim:
    verdict, why = decide(ok, lo, hi, int(n))
    if why:
        measure = f"{measure}; undetermined: {why}" if measure else f"undetermined: {why}"
    return Claim(cid, name or NAMES[cid], verdict, _num(statistic), _num(lo), _num(hi), int(n), measure, after)


def _rate_claim(cid: int, mask, test, measure: str, after: str = FINAL) -> Claim:
    r = stats.rate(mask)
    if r["n"] == 0:
        return _claim(cid, None, n=0, measure=measure + "; no data", after=after)
    return _claim(cid, bool(test(r)), r["rate"], r["lo"], r["hi"], r["n"], measure, after)


def seed_epoch_grid(seeds: pd.DataFrame) -> tuple[int, int] | None:
    """``(n_seeds, n_epochs)`` when the rows are every seed's epochs ``0 .. n_epochs - 1`` in (seed, epoch)
    order with the seeds increasing (as :func:`~acslwl_jax.output.tables.seeds_table`, the streamed
    ``seeds.parquet`` and ``merge_shards`` give them), else None."""
    epoch = seeds["epoch"].to_numpy()
    if len(epoch) == 0 or epoch.dtype.kind not in "iu":
        return None
    n_epochs = int(epoch.max()) + 1
    if n_epochs < 1 or len(epoch) % n_epochs:
        return None
    n_seeds = len(epoch) // n_epochs
    if not np.array_equal(epoch.reshape(n_seeds, n_epochs), np.broadcast_to(np.arange(n_epochs), (n_seeds, n_epochs))):
        return None
    seed = seeds["seed"].to_numpy()
    if seed.dtype.kind not in "iu":
        return None
    seed = seed.reshape(n_seeds, n_epochs)
    if not (np.all(seed == seed[:, :1]) and np.all(seed[1:, 0] > seed[:-1, 0])):
        return None
    return n_seeds, n_epochs


def _per_seed(seeds: pd.DataFrame, column: str, default: int = -1) -> np.ndarray:
    """A per-seed column (repeated on every row) at the seeds' epoch-0 rows, ordered by seed."""
    if column not in seeds.columns:
        n = int(np.count_nonzero(seeds["epoch"].to_numpy() == 0))
        return np.full(n, default)
    grid = seed_epoch_grid(seeds)
    if grid is not None:
        return seeds[column].to_numpy()[::grid[1]]
    first = seeds[["seed", "epoch", column]]
    first = first[first["epoch"].to_numpy() == 0].sort_values("seed")
    return first[column].to_numpy()


def after_epochs(seeds: pd.DataFrame, after: str = FINAL) -> tuple[np.ndarray, np.ndarray]:
    """Per seed (ordered by seed): the *after* epoch and whether the seed has one.

    ``after="final"``: the seed's final epoch, ``stop_epoch`` when it converged, else the last epoch;
    ``after="first"``: the first epoch played with the hidden variable, ``detect_epoch + 1``;
    ``after="last"``: the run's last epoch, the same for every seed. A seed has
    an after epoch when the hidden variable was added (``detect_epoch >= 0``) and the after epoch lies
    past ``detect_epoch`` and inside the run. Returns ``(epoch int[n_seeds], has bool[n_seeds])``.
    """
    if after not in AFTER:
        raise ValueError(f"after must be one of {AFTER}, got {after!r}")
    n_epochs = int(seeds["epoch"].max()) + 1
    detect = _per_seed(seeds, "detect_epoch").astype(np.int64)
    if after == FIRST:
        epoch = detect + 1
    elif after == LAST:
        epoch = np.full_like(detect, n_epochs - 1)
    else:
        stop = _per_seed(seeds, "stop_epoch").astype(np.int64)
        epoch = np.where(stop >= 0, stop, n_epochs - 1)
    has = (detect >= 0) & (epoch > detect) & (epoch < n_epochs)
    return np.clip(epoch, 0, n_epochs - 1), has


def after_rows(seeds: pd.DataFrame, after: str = FINAL) -> np.ndarray:
    """bool[rows]: the rows of the seeds' *after* epochs (:func:`after_epochs`), in table order."""
    idx, has = after_epochs(seeds, after)
    grid = seed_epoch_grid(seeds)
    if grid is not None:
        mask = np.zeros(grid, bool)
        mask[np.arange(grid[0]), idx] = has
        return mask.ravel()
    first = seeds["epoch"].to_numpy() == 0
    ids = np.sort(seeds["seed"].to_numpy()[first])
    pos = np.clip(np.searchsorted(ids, seeds["seed"].to_numpy()), 0, len(ids) - 1)
    return has[pos] & (seeds["epoch"].to_numpy() == idx[pos]) & (ids[pos] == seeds["seed"].to_numpy())


def before_after(seeds: pd.DataFrame, column: str, after: str = FINAL) -> tuple[np.ndarray, np.ndarray]:
    """Per seed: ``column`` in epoch 0 and in the seed's *after* epoch (:func:`after_epochs`; nan where
    there is none).

    Returns two float arrays [n_seeds] ordered by seed. Reads only ``seed``, ``epoch``,
    ``detect_epoch``, ``stop_epoch`` and ``column``: a table already in (seed, epoch) order with every
    epoch (:func:`seed_epoch_grid`) is reshaped as it is; any other is pivoted from those columns, sorted
    (never a sorted copy of the whole table: the summary of a million seeds reads ten million rows).
    """
    idx, has = after_epochs(seeds, after)
    grid = seed_epoch_grid(seeds)
    if grid is not None:  # the pivot of the sorted table, without sorting or pivoting
        n_seeds, n_epochs = grid
        wide = seeds[column].to_numpy(np.float64).reshape(n_seeds, n_epochs)
    else:
        s = seeds[["seed", "epoch", column]]
        wide = s.pivot(index="seed", columns="epoch", values=column).sort_index().to_numpy(np.float64)
    return wide[:, 0].copy(), np.where(has, wide[np.arange(len(wide)), idx], np.nan)


def claim0(control: pd.DataFrame | None, after: str = FINAL) -> Claim:
    measure = (f"no-fence control: share of seeds with a latent event (Wilson 95 %); holds when the upper "
               f"bound is <= {SPECIFICITY_MAX:g}")
    if control is None or len(control) == 0:
        return _claim(0, None, measure=measure + "; no control run (experiment.control=none)", after=after)
    detected = control["detected"].to_numpy()[control["epoch"].to_numpy() == 0]  # the column, not the rows
    return _rate_claim(0, detected, lambda r: r["hi"] <= SPECIFICITY_MAX, measure, after)


def claim1(seeds: pd.DataFrame, after: str = FINAL) -> Claim:
    first = seeds["detected"].to_numpy()[seeds["epoch"].to_numpy() == 0]  # the column, not the rows
    return _rate_claim(1, first, lambda r: r["lo"] > 0.5,
                       "share of seeds with a latent event in epoch 0 (Wilson 95 %)", after)


def _exact_bt_d(structure) -> np.ndarray:
    s = np.asarray(structure, bool)
    return s[:, 0] & s[:, 2] & ~s[:, 1] & ~s[:, 3]


def claim2(structure: np.ndarray, after: str = FINAL) -> Claim:
    return _rate_claim(2, _exact_bt_d(structure), lambda r: r["lo"] > 0.5,
                       "share of seeds whose final structure is exactly {D, BT} (Wilson 95 %)", after)


def neutral_activity(hv_card: int = 2) -> float:
    """``P(HV != 0)`` under the uniform prior of an HV with ``hv_card`` values, ``(K - 1) / K``: 0.5 for
    the paper's binary HV. Claim 3 asks for more than this (docs/model-choices.md, "An HV of cardinality 3")."""
    return (hv_card - 1) / hv_card


def check_unvisited_cells(hv: np.ndarray, structure: np.ndarray, hv_visits: np.ndarray | None,
                          hv_card: int = 2) -> None:
    """SPEC §7: in the {D, BT} seeds' learned ``P(HV=1 | BT_t, D_t)``, every (BT, D) cell that the last
    fit's data never visited is exactly 0.5 (the uniform prior of the MAP blend, or the MLE's
    fallback; an HV of cardinality K: ``P(HV != 0) = (K - 1) / K``). True by construction, so a
    violation is an engine bug.

    Args:
      hv: float[n, 5, 11 (or 1), 2, 2 (or 1)]; structure: bool[n, 4]; hv_visits: float[n, 5, *, 2, *]
        (summed over HA_t and TVF_t) or None (nothing to check); hv_card: K.
    Raises:
      ImplementationCheckError: naming how many seeds and cells break it.
    """
    exact = _exact_bt_d(structure)
    if hv_visits is None or not exact.any():
        return
    table = np.asarray(hv, np.float64)[exact][:, :, 0, :, 0]  # [k, d, bt]
    visits = np.asarray(hv_visits, np.float64)[exact].sum(axis=(2, 4))  # [k, d, bt]
    neutral = neutral_activity(hv_card)
    bad = (visits <= 0) & (np.abs(table - neutral) >= HALF_TOL)
    if bad.any():
        worst = float(np.max(np.abs(table[bad] - neutral)))
        raise ImplementationCheckError(
            f"claim 3 check: {int(bad.any(axis=(1, 2)).sum())} of {int(exact.sum())} {{D, BT}} seeds have "
            f"{int(bad.sum())} never-visited (BT, D) cells of P(HV=1 | BT, D) that are not {neutral:.4g} (largest "
            f"|P - {neutral:.4g}| = {worst:.3g}); the EM fallback for cells without data is broken")


def claim3(hv: np.ndarray, structure: np.ndarray, hv_visits: np.ndarray | None = None,
           after: str = FINAL, hv_card: int = 2) -> Claim:
    exact = _exact_bt_d(structure)
    n_seeds, k = len(exact), int(exact.sum())
    neutral = neutral_activity(hv_card)
    name = None if hv_card == 2 else (f"P(HV!=0 | BT=1, D=d) > {hv_card - 1}/{hv_card} for d = 1, 2 among the "
                                      f"{{BT, D}} seeds ({hv_card} HV values)")
    measure = "share of {D, BT} seeds with P(HV=1|BT=1,D=d) > 0.5, the smaller of d = 1, 2 (Wilson 95 %)"
    if hv_card != 2:
        measure = (f"share of {{D, BT}} seeds with P(HV!=0|BT=1,D=d) > {neutral:.4g} (the uniform prior of "
                   f"{hv_card} values), the smaller of d = 1, 2 (Wilson 95 %)")
    if after != FINAL:
        measure += "; final CPTs (only the final model's are kept)"
    check_unvisited_cells(hv, structure, hv_visits, hv_card)
    if k == 0:
        return _claim(3, None, measure=measure + "; no seed with structure {D, BT}", after=after, name=name)
    table = np.asarray(hv, np.float64)[exact][:, :, 0, :, 0]  # [k, d, bt]
    rates = [stats.rate(table[:, d, 1] > neutral + HALF_TOL) for d in (1, 2)]
    worst = min(rates, key=lambda r: r["lo"])
    ok: bool | None = all(r["lo"] > 0.5 for r in rates)
    if k < MIN_SUBPOPULATION or k < MIN_SUBPOPULATION_SHARE * n_seeds:
        ok = None
        measure += (f"; undetermined: {k} of {n_seeds} seeds have {{D, BT}} (needs >= {MIN_SUBPOPULATION} "
                    f"and >= {100 * MIN_SUBPOPULATION_SHARE:g} % of the seeds)")
    return _claim(3, ok, worst["rate"], worst["lo"], worst["hi"], worst["n"], measure, after, name)


def marginal_bt_table(cpt_bt: np.ndarray) -> np.ndarray:
    """Action-marginalised ``P(BT_{t+1} | HV, BT_t)`` from ``T_BT[bt', bt, sf, sa, h]`` (uniform over
    the 55 joint actions, as SPEC §7). Returns float[2 (h), 2 (bt), 2 (bt')]."""
    m = np.asarray(cpt_bt).mean(axis=(-3, -2))  # [..., bt', bt, h]
    return np.moveaxis(m, (-1, -2, -3), (-3, -2, -1))


def claim4(cpt_bt: np.ndarray, structure: np.ndarray, after: str = FINAL) -> Claim:
    with_bt = np.asarray(structure, bool)[:, 2]
    measure = (f"median over the seeds with BT in the structure of the uniform-marginal P(BT'=1|HV=1,BT=b) - "
               f"P(BT'=1|HV=0,BT=b) (order-statistic 95 %), the b with the smaller lower bound; holds when "
               f"both lower bounds are > {BT_EFFECT:g}")
    if after != FINAL:
        measure += "; final CPTs (only the final model's are kept)"
    if not with_bt.any():
        return _claim(4, None, measure=measure + "; no seed with BT in the structure", after=after)
    uni = marginal_bt_table(np.asarray(cpt_bt, np.float64)[with_bt])  # [k, h, bt, bt']
    res = {}
    for b in (0, 1):
        d = stats.paired_differences(uni[:, 0, b, 1], uni[:, 1, b, 1], ROUND_OFF)
        res[b] = stats.median_interval(d)
    worst = min(res, key=lambda b: res[b][1])
    med, lo, hi = res[worst]
    ok = all(r[1] > BT_EFFECT for r in res.values())
    measure += "; " + ", ".join(f"b={b}: {r[0]:+.3g} [{r[1]:+.3g}, {r[2]:+.3g}]" for b, r in res.items())
    return _claim(4, ok, med, lo, hi, int(with_bt.sum()), measure, after)


def claim5(seeds: pd.DataFrame, after: str = FINAL) -> Claim:
    needed = [*CLAIM5_COLUMNS, *(f"n_impossible_{v}" for v in CLAIM5_TARGETS), "steps"]
    missing = [c for c in needed if c not in seeds.columns]
    if missing:
        return _claim(5, None, measure=f"the seeds table has no {', '.join(missing)}", after=after)
    steps_b, steps_a = before_after(seeds, "steps", after)
    per = {}
    for v in CLAIM5_TARGETS:
        imp_b, imp_a = before_after(seeds, f"n_impossible_{v}", after)
        b, a = before_after(seeds, f"surprisal_{v}", after)
        possible = (steps_b - imp_b > 0) & (steps_a - imp_a > 0)  # a surprisal in both epochs
        t = stats.paired_test(np.where(possible, b, np.nan), np.where(possible, a, np.nan), tie_tol=ROUND_OFF)
        imp = stats.mean_interval(stats.paired_differences(imp_b, imp_a, ROUND_OFF))
        drop = -t["mean_diff"] / t["before_mean"] if t["n"] and t["before_mean"] > 0 else math.nan
        ok = (t["n"] > 0 and t["mean_hi"] < 0 and t["mean_diff"] <= -RELATIVE_DROP * t["before_mean"]
              and imp["n"] > 0 and imp["hi"] <= 0)
        per[v] = dict(test=t, imp=imp, drop=drop, ok=bool(ok))
    if all(p["test"]["n"] == 0 for p in per.values()):
        return _claim(5, None, measure="no seed with an epoch after learning", after=after)
    worst = min(per, key=lambda v: per[v]["drop"] if math.isfinite(per[v]["drop"]) else -math.inf)
    w = per[worst]["test"]
    parts = []
    for v, p in per.items():
        t, imp = p["test"], p["imp"]
        parts.append(f"{v} {t['mean_diff']:+.3g} [{t['mean_lo']:+.3g}, {t['mean_hi']:+.3g}] "
                     f"({-100 * p['drop']:+.1f} % of the before mean {t['before_mean']:.3g}; {t['n_ties']} ties; "
                     f"n={t['n']}), "
                     f"impossible {imp['value']:+.3g} [hi {imp['hi']:+.3g}]")
    measure = (f"mean paired difference (after - before) of surprisal_{worst} (nats, Student-t 95 %), the "
               f"smallest relative drop; holds when for BT, D and CU hi < 0, drop >= {100 * RELATIVE_DROP:g} % "
               f"of the before mean and the impossible count's hi <= 0: " + "; ".join(parts))
    return _claim(5, all(p["ok"] for p in per.values()), w["mean_diff"], w["mean_lo"], w["mean_hi"], w["n"],
                  measure, after)


def claim6(seeds: pd.DataFrame, after: str = FINAL) -> Claim:
    diffs = {}
    for col in ("bumps", "fence_steps"):
        if col not in seeds.columns:
            return _claim(6, None, measure=f"the seeds table has no {col}", after=after)
        diffs[col] = stats.mean_interval(stats.paired_differences(*before_after(seeds, col, after), ROUND_OFF))
    bumps, fence = diffs["bumps"], diffs["fence_steps"]
    measure = "mean paired difference of the bumps (after - before, Student-t 95 %)"
    if fence["n"]:
        measure += f"; fence steps {fence['value']:+.3g} [{fence['lo']:+.3g}, {fence['hi']:+.3g}]"
    if bumps["n"] == 0:
        return _claim(6, None, measure="no seed with an epoch after learning", after=after)
    ok = bumps["hi"] < 0 and fence["hi"] < 0
    verdict_fence, why = decide(True, fence["lo"], fence["hi"], fence["n"])
    if verdict_fence == UNDETERMINED:  # the fence part cannot be judged: neither can the claim
        ok = None
        measure += f"; undetermined: fence steps {why}"
    return _claim(6, ok, bumps["value"], bumps["lo"], bumps["hi"], bumps["n"], measure, after)


def claim7(seeds: pd.DataFrame, after: str = FINAL) -> Claim:
    b, a = before_after(seeds, "reached", after)
    has = np.isfinite(a)
    which = "the final epoch" if after == FINAL else "the first epoch with the HV"
    measure = f"reach rate, the smaller of epoch 0 and {which} (Wilson 95 %)"
    if not has.any():
        return _claim(7, None, measure="no seed with an epoch after learning", after=after)
    rb, ra = stats.rate(b[has] > 0.5), stats.rate(a[has] > 0.5)
    worst = min((rb, ra), key=lambda r: r["lo"])
    measure += f"; before {100 * rb['rate']:.1f} %, after {100 * ra['rate']:.1f} %"
    ok = rb["lo"] > 0.5 and ra["lo"] > 0.5
    return _claim(7, ok, worst["rate"], worst["lo"], worst["hi"], worst["n"], measure, after)


def evaluate(seeds: pd.DataFrame, hv: np.ndarray, cpt_bt: np.ndarray, structure: np.ndarray,
             hv_visits: np.ndarray | None = None, control: pd.DataFrame | None = None,
             after: str = FINAL, hv_card: int = 2) -> list[Claim]:
    """Score claims 0-7 of SPEC §7 for one run.

    Args:
      seeds: the run's seeds table (one row per seed and epoch; ``seeds.parquet`` columns).
      hv: float[n_seeds, 5, 11, 2, 2], final P(HV=1 | x_t) per seed (``cpts.npz["hv"]``).
      cpt_bt: float[n_seeds, 2, 2, 5, 11, 2], final BT CPT per seed (``cpts.npz["cpt_BT"]``).
      structure: bool[n_seeds, 4], final HV parents (= children), all False without HV.
      hv_visits: optional float[n_seeds, 5, 11, 2, 2], transitions per state in the last fit's data
        (``cpts.npz["hv_visits"]``); without it claim 3's implementation check is skipped.
      control: the no-fence control's rows (``control.parquet``) or None.
      after: ``"final"`` (the run's claims) or ``"first"`` (:func:`after_epochs`).
      hv_card: K, the HV's cardinality (``em.hv_card``): ``hv`` is then ``P(HV != 0 | x_t)`` and
        ``cpt_bt`` the binary view of ``output.stream.binary_bt``.

    Returns:
      eight :class:`Claim`, ids 0-7, each with ``after``.

    Raises:
      ImplementationCheckError: claim 3's check (:func:`check_unvisited_cells`) fails.
    """
    return [claim0(control, after), claim1(seeds, after), claim2(structure, after),
            claim3(hv, structure, hv_visits, after, hv_card), claim4(cpt_bt, structure, after), claim5(seeds, after),
            claim6(seeds, after), claim7(seeds, after)]


def evaluate_run(path, after: str = FINAL) -> list[Claim]:
    """:func:`evaluate` from a run directory's files (``seeds.parquet``, ``cpts.npz``, ``control.parquet``;
    a streamed run's ``cpts/`` shards: read them with ``output.stream.read_cpts`` and call :func:`evaluate`)."""
    path = pathlib.Path(path)
    seeds = pd.read_parquet(path / "seeds.parquet")
    cpts = np.load(path / "cpts.npz")
    control = pd.read_parquet(path / "control.parquet") if (path / "control.parquet").exists() else None
    visits = cpts["hv_visits"] if "hv_visits" in cpts else None
    bt = cpts["cpt_BT_binary"] if "cpt_BT_binary" in cpts else cpts["cpt_BT"]  # em.hv_card > 2: stream.binary_bt
    return evaluate(seeds, cpts["hv"], bt, cpts["structure"], visits, control, after, int(cpts["cpt_BT"].shape[-1]))


def as_records(claims: list[Claim]) -> list[dict]:
    """The claims as JSON-able dicts (``summary.json["claims"]`` / ``["claims_first"]``)."""
    return [c.as_dict() for c in claims]


def from_summary(path, after: str = FINAL) -> list[dict]:
    """``summary.json["claims"]`` (``after="final"``), ``["claims_first"]`` or ``["claims_last"]`` of a run
    directory (``[]`` when the run has none, e.g. written before them)."""
    summary = json.loads((pathlib.Path(path) / "summary.json").read_text())
    return summary.get(SUMMARY_KEYS[after]) or []


def claim_columns(claims: list[dict], first: list[dict] | None = None, last: list[dict] | None = None) -> dict:
    """Flat columns of one run (aggregate table): ``claim<id>_verdict``, ``_stat``, ``_lo``, ``_hi`` of the
    final claims and, from ``first`` / ``last``, ``claim<id>_first_verdict`` / ``claim<id>_last_verdict``."""
    out: dict = {}
    first_by_id = {c["id"]: c for c in (first or [])}
    last_by_id = {c["id"]: c for c in (last or [])}
    for c in claims:
        i = c["id"]
        out[f"claim{i}_verdict"] = c["verdict"]
        for key, name in (("statistic", "stat"), ("lo", "lo"), ("hi", "hi")):
            v = c.get(key)
            out[f"claim{i}_{name}"] = math.nan if v is None else float(v)
        if first is not None:
            out[f"claim{i}_first_verdict"] = first_by_id.get(i, {}).get("verdict")
        if last is not None:
            out[f"claim{i}_last_verdict"] = last_by_id.get(i, {}).get("verdict")
    return out


def table(claims: list[Claim] | list[dict]) -> pd.DataFrame:
    """The claims as a DataFrame (one row per claim; ``after`` says which epoch was *after*)."""
    rows = [c.as_dict() if isinstance(c, Claim) else dict(c) for c in claims]
    return pd.DataFrame(rows, columns=["id", "name", "verdict", "statistic", "lo", "hi", "n", "after", "measure"])


def side_by_side(final: list[dict], first: list[dict], last: list[dict] | None = None) -> pd.DataFrame:
    """Final and first (and, given, last) verdicts of one run in one table: ``id, name, final, first[, last]``
    with each cell ``verdict: statistic [lo, hi] (n=...)``."""
    def cell(c):
        if c is None:
            return "-"
        stat = "-" if c["statistic"] is None else f"{c['statistic']:.3g}"
        ci = "" if c["lo"] is None or c["hi"] is None else f" [{c['lo']:.3g}, {c['hi']:.3g}]"
        return f"{c['verdict']}: {stat}{ci} (n={c['n']})"

    by_first = {c["id"]: c for c in first}
    by_last = None if last is None else {c["id"]: c for c in last}
    rows = []
    for c in final:
        row = {"id": c["id"], "name": c["name"], "final": cell(c), "first": cell(by_first.get(c["id"]))}
        if by_last is not None:
            row["last"] = cell(by_last.get(c["id"]))
        rows.append(row)
    return pd.DataFrame(rows)


def convergence(seeds: pd.DataFrame) -> dict:
    """``summary.json["convergence"]`` (SPEC §6): ``converged_share`` (seeds with ``stop_epoch >= 0``:
    they converged under ``experiment.stop``) and ``not_converged_share`` (seeds that reached
    ``max_epochs`` without converging), each ``{rate, lo, hi, k, n}`` with its Wilson 95 % interval; the
    median number of epochs played while learning (``stop_epoch + 1``, ``max_epochs`` for a seed that
    never converged) over all seeds and over the converged ones.

    ``stop_selection``: is the convergence epoch a fair episode of the final model? Over the seeds that
    converged before the last epoch (so that their final model, frozen, played ``max_epochs - 1 -
    stop_epoch`` more epochs on fresh keys), the paired mean differences *replays - convergence epoch*
    of the bumps and of reaching the target (the replays' mean per seed), ``{value, lo, hi, n}`` with
    Student-t 95 % intervals (None without such seeds). 0 inside the interval: the stopping epoch is
    representative; bumps above 0: the stop rule picked an easy episode (read ``claims_last``)."""
    stop = _per_seed(seeds, "stop_epoch")
    n_epochs = int(seeds.epoch.max()) + 1
    converged = stop >= 0
    epochs = np.where(converged, stop + 1, n_epochs)
    conv_epochs = epochs[converged]
    return {"converged_share": stats.rate(converged), "not_converged_share": stats.rate(~converged),
            "median_epochs": float(np.median(epochs)) if len(epochs) else math.nan,
            "median_epochs_converged": float(np.median(conv_epochs)) if len(conv_epochs) else None,
            "max_epochs": n_epochs, "stop_selection": stop_selection(seeds)}


def stop_selection(seeds: pd.DataFrame) -> dict | None:
    """``convergence()["stop_selection"]``: replays of the final model minus its convergence epoch, paired
    per seed over the seeds with ``0 <= stop_epoch < max_epochs - 1``; ``{bumps: {value, lo, hi, n},
    reached: {value, lo, hi, n}, n}``, or None when no seed has a replay."""
    stop = _per_seed(seeds, "stop_epoch").astype(np.int64)
    wide = {c: _wide(seeds, c) for c in ("bumps", "reached")}
    n_epochs = wide["bumps"].shape[1]
    idx = np.flatnonzero((stop >= 0) & (stop < n_epochs - 1))
    if idx.size == 0:
        return None
    later = np.arange(n_epochs)[None, :] > stop[idx, None]  # [k, epochs]: the replays
    out: dict = {"n": int(idx.size)}
    for c, w in wide.items():
        at_stop = w[idx, stop[idx]]
        replays = np.where(later, w[idx], 0.0).sum(axis=1) / later.sum(axis=1)
        m = stats.mean_interval(replays - at_stop)
        out[c] = {"value": m["value"], "lo": m["lo"], "hi": m["hi"], "n": m["n"]}
    return out


def _wide(seeds: pd.DataFrame, column: str) -> np.ndarray:
    """float64[n_seeds, n_epochs]: ``column`` per (seed, epoch), seeds in order."""
    grid = seed_epoch_grid(seeds)
    if grid is not None:
        return seeds[column].to_numpy().astype(np.float64).reshape(grid)
    s = seeds[["seed", "epoch", column]]
    return s.pivot(index="seed", columns="epoch", values=column).sort_index().to_numpy(np.float64)


IMPROVED_WINDOW = 3  # improved_share: the run's last 3 epochs


def learning_curve(seeds: pd.DataFrame) -> dict:
    """``summary.json["learning_curve"]`` (SPEC §7): the population's learning curve and who improved.

    ``epochs``: per epoch e, ``{epoch, n, bumps: {mean, lo, hi} (Student-t 95 %), reached: {rate, lo, hi,
    k, n} (Wilson 95 %), still_learning: {rate, lo, hi, k, n}}``; a seed is still learning in epoch e
    when it had not converged before it (``stop_epoch < 0`` or ``stop_epoch >= e``). A converged seed's
    later epochs are played with its final model, so every epoch averages over all seeds.

    ``improved_share``: the share of seeds (Wilson 95 %) whose bumps in **each** of the run's last
    ``min(3, max_epochs - 1)`` epochs (``window``: epochs ``max_epochs - 3 .. max_epochs - 1``, whatever the
    seed's convergence epoch) are below their epoch-0 bumps. For a seed that converged early these are
    three independent episodes of the model the loop ended with; for the others its last three
    learning epochs. A seed without a bump in epoch 0 cannot improve. None with one epoch.
    """
    epoch = seeds["epoch"].to_numpy()
    n_epochs = int(epoch.max()) + 1
    stop = _per_seed(seeds, "stop_epoch")
    grid = seed_epoch_grid(seeds)
    if grid is not None:
        bumps = seeds["bumps"].to_numpy(np.float64).reshape(grid)
        reached = seeds["reached"].to_numpy().astype(bool).reshape(grid)
    else:
        s = seeds[["seed", "epoch", "bumps", "reached"]]
        bumps = s.pivot(index="seed", columns="epoch", values="bumps").sort_index().to_numpy(np.float64)
        reached = s.pivot(index="seed", columns="epoch", values="reached").sort_index().to_numpy() == 1
    rows = []
    for e in range(n_epochs):
        ok = np.isfinite(bumps[:, e])
        m = stats.mean_interval(bumps[ok, e])
        rows.append({"epoch": e, "n": int(ok.sum()),
                     "bumps": {"mean": m["value"], "lo": m["lo"], "hi": m["hi"]},
                     "reached": stats.rate(reached[ok, e]),
                     "still_learning": stats.rate(((stop < 0) | (stop >= e))[ok])})
    improved = None
    window = list(range(max(1, n_epochs - IMPROVED_WINDOW), n_epochs))
    if window:
        better = np.all(bumps[:, window] < bumps[:, :1], axis=1)
        improved = {**stats.rate(better), "window": window}
    return {"epochs": rows, "improved_share": improved}
