"""The paper's claims as verdicts of any run (SPEC §7; thresholds of docs/reproduction.md).

Every run scores the eight claims of SPEC §7 from its own tables. :func:`evaluate` returns one
:class:`Claim` per claim, ``{id, name, verdict, statistic, lo, hi, n, measure}``, with ``verdict``
one of ``holds | fails | undetermined`` (undetermined: the run has no data for the claim, e.g. no
control run for claim 0 or no seed with a hidden variable for claims 3-7). ``summary.json["claims"]``
is this list, the aggregate table has ``claim<id>_verdict/_stat/_lo/_hi`` columns, and
``scripts/reproduction.py`` and the notebooks print it; none of them keeps verdict logic of its own.

*Before* is epoch 0 (the initial DDN, no hidden variable); *after* is each seed's first epoch played
with the hidden variable (``detect_epoch + 1``, the paper's "after learning"); claims 5-7 pair
the two over the seeds that have both. Rates carry Wilson 95 % intervals (``stats.rate``).

0. specificity: the no-fence control (``experiment.control=no_fence``: same seeds, no fence, one
   epoch) detects a latent variable in fewer than half of the seeds: Wilson upper bound of the
   control's detection rate < 0.5 (the ideal rate is alpha). Statistic: that rate.
1. detection in epoch 0: Wilson lower bound of the epoch-0 detection rate > 0.5.
2. related variables exactly {BT, D}: Wilson lower bound of the share of seeds whose final
   structure (HV parents = children) is exactly {D, BT} > 0.5.
3. learned P(HV=1 | BT=1, D=d) > 0.5 for d = 1 and d = 2 in more than half of the {D, BT} seeds
   (Wilson lower bound of each share > 0.5), and every (BT, D) cell that the last fit's data never
   visited is exactly 0.5 in every such seed. Statistic: the smaller of the two shares.
4. the action-marginalised (uniform over the 55 actions) P(BT'=1 | HV=1, BT=b) exceeds
   P(BT'=1 | HV=0, BT=b) for b = 0 and b = 1 in more than half of the seeds with BT in the structure
   (Wilson lower bound of each share > 0.5). Statistic: the smaller share.
5. the BT, D and utility surprises drop after learning, judged by floor-invariant statistics: for
   each of ``cs_median_BT``, ``cs_median_D`` and ``cs_median_CU`` (median C_S over the executed steps
   whose outcome the model thought possible) the one-sided Wilcoxon signed-rank test of
   "after < before" has p < 0.05. Statistic: the median paired difference of the least convincing
   of the three (largest p), with its order-statistic 95 % interval.
6. fewer bumps and the fence passed sooner: the paired mean differences (after - before) of
   ``bumps`` and of ``fence_steps`` (steps spent left of the fence) both have a 95 % upper bound
   below 0. Statistic: the mean difference of the bumps.
7. the target is reached before and after: Wilson lower bounds of the reach rate in epoch 0 and in
   the after epoch both > 0.5. Statistic: the smaller rate.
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
ALPHA = 0.05  # level of the paired tests of claim 5
HALF_TOL = 1e-6  # |P - 0.5| below this counts as exactly 0.5 (float32 round-off)

NAMES = {
    0: "specificity: no latent variable detected without the fence",
    1: "a latent variable is detected in epoch 0",
    2: "the related variables are exactly {BT, D}",
    3: "P(HV=1 | BT=1, D=d) > 0.5 for d = 1, 2, and 0.5 in unvisited cells",
    4: "marginal P(BT'=1 | HV=1, BT=b) > P(BT'=1 | HV=0, BT=b) for b = 0, 1",
    5: "BT, D and utility surprises drop after learning (floor-invariant, paired)",
    6: "fewer bumps and the fence passed sooner after learning",
    7: "the target is reached before and after learning",
}
CLAIM5_COLUMNS = ("cs_median_BT", "cs_median_D", "cs_median_CU")


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim's verdict: the statistic it rests on, its 95 % interval and the seeds behind it."""

    id: int
    name: str
    verdict: str  # holds | fails | undetermined
    statistic: float | None
    lo: float | None
    hi: float | None
    n: int
    measure: str  # what the statistic is

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _claim(cid: int, verdict: str, statistic=None, lo=None, hi=None, n: int = 0, measure: str = "") -> Claim:
    return Claim(cid, NAMES[cid], verdict, _num(statistic), _num(lo), _num(hi), int(n), measure)


def _rate_claim(cid: int, mask, test, measure: str) -> Claim:
    r = stats.rate(mask)
    if r["n"] == 0:
        return _claim(cid, UNDETERMINED, n=0, measure=measure)
    return _claim(cid, HOLDS if test(r) else FAILS, r["rate"], r["lo"], r["hi"], r["n"], measure)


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


def before_after(seeds: pd.DataFrame, column: str) -> tuple[np.ndarray, np.ndarray]:
    """Per seed: ``column`` in epoch 0 and in the first epoch with the HV (nan where there is none).

    Returns two float arrays [n_seeds] ordered by seed. Reads only ``seed``, ``epoch``,
    ``detect_epoch`` and ``column``: a table already in (seed, epoch) order with every epoch
    (:func:`seed_epoch_grid`) is reshaped as it is; any other is pivoted from those four columns, sorted
    (never a sorted copy of the whole table: the summary of a million seeds reads ten million rows).
    """
    grid = seed_epoch_grid(seeds)
    if grid is not None:  # the pivot of the sorted table, without sorting or pivoting
        n_seeds, n_epochs = grid
        wide = seeds[column].to_numpy(np.float64).reshape(n_seeds, n_epochs)
        detect = seeds["detect_epoch"].to_numpy()[::n_epochs]  # the epoch-0 rows, by seed
        after_epoch = detect + 1
        has = (detect >= 0) & (after_epoch < n_epochs)
        idx = np.clip(after_epoch, 0, n_epochs - 1)
        after = np.where(has, wide[np.arange(n_seeds), idx], np.nan)
        return wide[:, 0].copy(), after
    s = seeds[list(dict.fromkeys(["seed", "epoch", "detect_epoch", column]))].sort_values(["seed", "epoch"])
    n_epochs = int(s.epoch.max()) + 1
    first = s[s.epoch == 0]
    after_epoch = first.detect_epoch.to_numpy() + 1
    has = (first.detect_epoch.to_numpy() >= 0) & (after_epoch < n_epochs)
    wide = s.pivot(index="seed", columns="epoch", values=column).to_numpy(np.float64)
    idx = np.clip(after_epoch, 0, n_epochs - 1)
    after = np.where(has, wide[np.arange(len(wide)), idx], np.nan)
    return wide[:, 0], after


def claim0(control: pd.DataFrame | None) -> Claim:
    measure = "no-fence control: share of seeds with a latent event (Wilson 95 %)"
    if control is None or len(control) == 0:
        return _claim(0, UNDETERMINED, measure=measure + "; no control run (experiment.control=none)")
    return _rate_claim(0, control[control.epoch == 0].detected.to_numpy(), lambda r: r["hi"] < 0.5, measure)


def claim1(seeds: pd.DataFrame) -> Claim:
    first = seeds["detected"].to_numpy()[seeds["epoch"].to_numpy() == 0]  # the column, not the rows
    return _rate_claim(1, first, lambda r: r["lo"] > 0.5,
                       "share of seeds with a latent event in epoch 0 (Wilson 95 %)")


def claim2(structure: np.ndarray) -> Claim:
    s = np.asarray(structure, bool)
    exact = s[:, 0] & s[:, 2] & ~s[:, 1] & ~s[:, 3]
    return _rate_claim(2, exact, lambda r: r["lo"] > 0.5,
                       "share of seeds whose final structure is exactly {D, BT} (Wilson 95 %)")


def claim3(hv: np.ndarray, structure: np.ndarray, hv_visits: np.ndarray | None = None) -> Claim:
    s = np.asarray(structure, bool)
    exact = s[:, 0] & s[:, 2] & ~s[:, 1] & ~s[:, 3]
    measure = "share of {D, BT} seeds with P(HV=1|BT=1,D=d) > 0.5, the smaller of d = 1, 2 (Wilson 95 %)"
    if not exact.any():
        return _claim(3, UNDETERMINED, measure=measure + "; no seed with structure {D, BT}")
    table = np.asarray(hv, np.float64)[exact][:, :, 0, :, 0]  # [k, d, bt]
    rates = [stats.rate(table[:, d, 1] > 0.5 + HALF_TOL) for d in (1, 2)]
    worst = min(rates, key=lambda r: r["lo"])
    half_ok = True
    if hv_visits is not None:
        visits = np.asarray(hv_visits, np.float64)[exact].sum(axis=(2, 4))  # [k, d, bt]
        unvisited = visits <= 0
        half_ok = bool(np.all(np.abs(table[unvisited] - 0.5) < HALF_TOL))
        if not half_ok:
            measure += "; an unvisited cell is not 0.5"
    ok = all(r["lo"] > 0.5 for r in rates) and half_ok
    return _claim(3, HOLDS if ok else FAILS, worst["rate"], worst["lo"], worst["hi"], worst["n"], measure)


def marginal_bt_table(cpt_bt: np.ndarray) -> np.ndarray:
    """Action-marginalised ``P(BT_{t+1} | HV, BT_t)`` from ``T_BT[bt', bt, sf, sa, h]`` (uniform over
    the 55 joint actions, as SPEC §7). Returns float[2 (h), 2 (bt), 2 (bt')]."""
    m = np.asarray(cpt_bt).mean(axis=(-3, -2))  # [..., bt', bt, h]
    return np.moveaxis(m, (-1, -2, -3), (-3, -2, -1))


def claim4(cpt_bt: np.ndarray, structure: np.ndarray) -> Claim:

    with_bt = np.asarray(structure, bool)[:, 2]
    measure = ("share of seeds with BT in the structure whose uniform-marginal P(BT'=1|HV=1,BT=b) > "
               "P(BT'=1|HV=0,BT=b), the smaller of b = 0, 1 (Wilson 95 %)")
    if not with_bt.any():
        return _claim(4, UNDETERMINED, measure=measure + "; no seed with BT in the structure")
    uni = marginal_bt_table(np.asarray(cpt_bt, np.float64)[with_bt])  # [k, h, bt, bt']
    rates = [stats.rate(uni[:, 1, b, 1] > uni[:, 0, b, 1] + HALF_TOL) for b in (0, 1)]
    worst = min(rates, key=lambda r: r["lo"])
    ok = all(r["lo"] > 0.5 for r in rates)
    return _claim(4, HOLDS if ok else FAILS, worst["rate"], worst["lo"], worst["hi"], worst["n"], measure)


def claim5(seeds: pd.DataFrame) -> Claim:
    tests = {}
    for col in CLAIM5_COLUMNS:
        if col not in seeds.columns:
            return _claim(5, UNDETERMINED, measure=f"the seeds table has no {col}")
        tests[col] = stats.paired_test(*before_after(seeds, col))
    n = min(t["n"] for t in tests.values())
    if n == 0:
        return _claim(5, UNDETERMINED, measure="no seed with an epoch after learning")
    worst_col = max(tests, key=lambda c: tests[c]["p_less"])
    w = tests[worst_col]
    ok = all(t["p_less"] < ALPHA for t in tests.values())
    ps = ", ".join(f"{c.removeprefix('cs_median_')} p={t['p_less']:.2g}" for c, t in tests.items())
    measure = (f"median paired difference (after - before) of {worst_col}, the least convincing; "
               f"one-sided Wilcoxon: {ps}")
    return _claim(5, HOLDS if ok else FAILS, w["median_diff"], w["lo"], w["hi"], w["n"], measure)


def claim6(seeds: pd.DataFrame) -> Claim:
    diffs = {}
    for col in ("bumps", "fence_steps"):
        if col not in seeds.columns:
            return _claim(6, UNDETERMINED, measure=f"the seeds table has no {col}")
        b, a = before_after(seeds, col)
        diffs[col] = stats.mean_interval(a - b)
    bumps, fence = diffs["bumps"], diffs["fence_steps"]
    measure = (f"mean paired difference of the bumps (after - before, 95 %); fence steps "
               f"{fence['value']:+.3g} [{fence['lo']:+.3g}, {fence['hi']:+.3g}]" if fence["n"] else
               "mean paired difference of the bumps (after - before, 95 %)")
    if bumps["n"] == 0:
        return _claim(6, UNDETERMINED, measure="no seed with an epoch after learning")
    ok = bumps["hi"] < 0 and fence["hi"] < 0
    return _claim(6, HOLDS if ok else FAILS, bumps["value"], bumps["lo"], bumps["hi"], bumps["n"], measure)


def claim7(seeds: pd.DataFrame) -> Claim:
    b, a = before_after(seeds, "reached")
    has = np.isfinite(a)
    measure = "reach rate, the smaller of epoch 0 and the first epoch with the HV (Wilson 95 %)"
    if not has.any():
        return _claim(7, UNDETERMINED, measure="no seed with an epoch after learning")
    rb, ra = stats.rate(b[has] > 0.5), stats.rate(a[has] > 0.5)
    worst = min((rb, ra), key=lambda r: r["lo"])
    measure += f"; before {100 * rb['rate']:.1f} %, after {100 * ra['rate']:.1f} %"
    ok = rb["lo"] > 0.5 and ra["lo"] > 0.5
    return _claim(7, HOLDS if ok else FAILS, worst["rate"], worst["lo"], worst["hi"], worst["n"], measure)


def evaluate(seeds: pd.DataFrame, hv: np.ndarray, cpt_bt: np.ndarray, structure: np.ndarray,
             hv_visits: np.ndarray | None = None, control: pd.DataFrame | None = None) -> list[Claim]:
    """Score claims 0-7 of SPEC §7 for one run.

    Args:
      seeds: the run's seeds table (one row per seed and epoch; ``seeds.parquet`` columns).
      hv: float[n_seeds, 5, 11, 2, 2], final P(HV=1 | x_t) per seed (``cpts.npz["hv"]``).
      cpt_bt: float[n_seeds, 2, 2, 5, 11, 2], final BT CPT per seed (``cpts.npz["cpt_BT"]``).
      structure: bool[n_seeds, 4], final HV parents (= children), all False without HV.
      hv_visits: optional float[n_seeds, 5, 11, 2, 2], transitions per state in the last fit's data
        (``cpts.npz["hv_visits"]``); without it claim 3 does not check the unvisited cells.
      control: the no-fence control's rows (``control.parquet``) or None.

    Returns:
      eight :class:`Claim`, ids 0-7.
    """
    return [claim0(control), claim1(seeds), claim2(structure), claim3(hv, structure, hv_visits),
            claim4(cpt_bt, structure), claim5(seeds), claim6(seeds), claim7(seeds)]


def evaluate_run(path) -> list[Claim]:
    """:func:`evaluate` from a run directory's files (``seeds.parquet``, ``cpts.npz``, ``control.parquet``)."""
    path = pathlib.Path(path)
    seeds = pd.read_parquet(path / "seeds.parquet")
    cpts = np.load(path / "cpts.npz")
    control = pd.read_parquet(path / "control.parquet") if (path / "control.parquet").exists() else None
    visits = cpts["hv_visits"] if "hv_visits" in cpts else None
    return evaluate(seeds, cpts["hv"], cpts["cpt_BT"], cpts["structure"], visits, control)


def as_records(claims: list[Claim]) -> list[dict]:
    """The claims as JSON-able dicts (``summary.json["claims"]``)."""
    return [c.as_dict() for c in claims]


def from_summary(path) -> list[dict]:
    """``summary.json["claims"]`` of a run directory (``[]`` for runs written before claims)."""
    summary = json.loads((pathlib.Path(path) / "summary.json").read_text())
    return summary.get("claims") or []


def claim_columns(claims: list[dict]) -> dict:
    """Flat ``claim<id>_verdict``, ``_stat``, ``_lo``, ``_hi`` columns of one run (aggregate table)."""
    out: dict = {}
    for c in claims:
        i = c["id"]
        out[f"claim{i}_verdict"] = c["verdict"]
        for key, name in (("statistic", "stat"), ("lo", "lo"), ("hi", "hi")):
            v = c.get(key)
            out[f"claim{i}_{name}"] = math.nan if v is None else float(v)
    return out


def table(claims: list[Claim] | list[dict]) -> pd.DataFrame:
    """The claims as a DataFrame (one row per claim)."""
    rows = [c.as_dict() if isinstance(c, Claim) else dict(c) for c in claims]
    return pd.DataFrame(rows, columns=["id", "name", "verdict", "statistic", "lo", "hi", "n", "measure"])


def convergence(seeds: pd.DataFrame) -> dict:
    """``summary.json["convergence"]``: share of seeds that stopped (Wilson 95 %) and the median
    number of epochs played while learning (``stop_epoch + 1``; ``max_epochs`` for a seed that never
    stopped), over all seeds."""
    first = seeds["epoch"].to_numpy() == 0
    n_epochs = int(seeds.epoch.max()) + 1
    stop = (seeds["stop_epoch"].to_numpy()[first] if "stop_epoch" in seeds.columns
            else np.full(int(np.count_nonzero(first)), -1))
    r = stats.rate(stop >= 0)
    epochs = np.where(stop >= 0, stop + 1, n_epochs)
    stopped_epochs = epochs[stop >= 0]
    return {"stopped_share": r["rate"], "lo": r["lo"], "hi": r["hi"], "k": r["k"], "n": r["n"],
            "median_epochs": float(np.median(epochs)) if len(epochs) else math.nan,
            "median_epochs_stopped": float(np.median(stopped_epochs)) if len(stopped_epochs) else None,
            "max_epochs": n_epochs}
