"""The claims module (SPEC §7) on synthetic tables with known verdicts: each claim holds on one and
fails on another; no data gives 'undetermined'."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from acslwl_jax.output import claims, stats

N = 60  # seeds
E = 3  # epochs


def seeds_table(good: bool, rng_seed: int = 0) -> pd.DataFrame:
    """Two epochs' worth of per-seed rows; ``good`` = the paper's claims 1, 5, 6, 7 are true."""
    r = np.random.default_rng(rng_seed)
    rows = []
    for s in range(N):
        for e in range(E):
            after = e >= 1
            drop = good and after
            rows.append(dict(
                seed=s, epoch=e, detected=(good or s % 3 == 0) if e == 0 else True,
                detect_epoch=0, stop_epoch=-1, hv_active=after,
                bumps=(3 if drop else 14) + r.integers(0, 3), fence_steps=(5 if drop else 16) + r.integers(0, 3),
                reached=bool(good or s % 4 == 0),
                cs_median_BT=(0.2 if drop else 1.0) + 0.1 * r.random(),
                cs_median_D=(0.3 if drop else 0.9) + 0.1 * r.random(),
                cs_median_CU=(0.5 if drop else 1.2) + 0.1 * r.random(),
            ))
    return pd.DataFrame(rows)


def structure(good: bool) -> np.ndarray:
    s = np.zeros((N, 4), bool)
    s[:, 2] = True
    s[:, 0] = True if good else (np.arange(N) % 5 == 0)
    return s


def hv_table(good: bool) -> np.ndarray:
    hv = np.full((N, 5, 11, 2, 2), 0.5)
    hv[:, 1, :, 1, :] = 0.9 if good else 0.3
    hv[:, 2, :, 1, :] = 0.8 if good else 0.6
    hv[:, 0, :, 0, :] = 0.2  # a visited cell
    return hv


def hv_visits() -> np.ndarray:
    v = np.zeros((N, 5, 11, 2, 2))
    v[:, 1, 5, 1, 0] = v[:, 2, 5, 1, 0] = v[:, 0, 5, 0, 0] = 3.0
    return v


def cpt_bt(good: bool) -> np.ndarray:
    t = np.zeros((N, 2, 2, 5, 11, 2))
    t[:, 1, 0], t[:, 1, 1] = 0.05, 0.4  # P(BT'=1 | BT=b), h = 0 and h = 1 alike
    if good:
        t[:, 1, 0, ..., 1], t[:, 1, 1, ..., 1] = 0.15, 0.7
    t[:, 0] = 1.0 - t[:, 1]
    return t


def control(good: bool) -> pd.DataFrame:
    return pd.DataFrame({"seed": np.arange(N), "epoch": 0, "detected": np.arange(N) % (10 if good else 2) == 0})


def run(good: bool, **kw) -> dict[int, claims.Claim]:
    args = dict(seeds=seeds_table(good), hv=hv_table(good), cpt_bt=cpt_bt(good), structure=structure(good),
                hv_visits=hv_visits(), control=control(good))
    args.update(kw)
    return {c.id: c for c in claims.evaluate(**args)}


def test_every_claim_holds_on_the_good_tables():
    got = run(True)
    assert sorted(got) == list(range(8))
    for i, c in got.items():
        assert c.verdict == claims.HOLDS, (i, c)
        assert c.n > 0 and c.name == claims.NAMES[i]


def test_every_claim_fails_on_the_bad_tables():
    got = run(False)
    for i, c in got.items():
        assert c.verdict == claims.FAILS, (i, c)


def test_statistics_and_intervals():
    good = run(True)
    assert good[1].statistic == 1.0 and good[1].lo == pytest.approx(stats.wilson_interval(N, N)[0])
    assert good[0].statistic == pytest.approx(0.1) and good[0].hi < 0.5
    assert good[6].statistic == pytest.approx(-11.0, abs=1.0) and good[6].hi < 0
    assert good[5].statistic < 0 and good[5].hi < 0
    bad = run(False)
    assert bad[2].statistic == pytest.approx(0.2)  # 12 of 60 seeds have {D, BT}


def test_an_unvisited_cell_that_is_not_one_half_fails_claim_3():
    hv = hv_table(True)
    hv[:, 4, :, 1, :] = 0.7  # never visited, yet not 0.5
    assert run(True, hv=hv)[3].verdict == claims.FAILS
    # without visit counts the check is skipped
    assert run(True, hv=hv, hv_visits=None)[3].verdict == claims.HOLDS


def test_missing_data_is_undetermined():
    got = run(True, control=None)
    assert got[0].verdict == claims.UNDETERMINED
    none = np.zeros((N, 4), bool)
    no_hv = seeds_table(True).assign(detect_epoch=-1)
    got = run(True, structure=none, seeds=no_hv)
    for i in (3, 4, 5, 6, 7):
        assert got[i].verdict == claims.UNDETERMINED, i
    assert got[2].verdict == claims.FAILS


def test_claim_columns_and_convergence():
    cols = claims.claim_columns(claims.as_records(list(run(True).values())))
    assert cols["claim1_verdict"] == "holds" and cols["claim1_stat"] == 1.0
    assert set(cols) == {f"claim{i}_{k}" for i in range(8) for k in ("verdict", "stat", "lo", "hi")}
    s = seeds_table(True)
    s["stop_epoch"] = np.where(s.seed < 30, 2, -1)
    conv = claims.convergence(s)
    assert conv["stopped_share"] == 0.5 and conv["lo"] < 0.5 < conv["hi"]
    assert conv["median_epochs"] == 3.0  # 30 seeds stopped after epoch 2 (3 epochs), 30 ran all 3


def test_paired_test_wilcoxon_one_sided():
    r = np.random.default_rng(1)
    before = r.normal(1.0, 0.1, 40)
    res = stats.paired_test(before, before - 0.3 + r.normal(0, 0.05, 40))
    assert res["p_less"] < 1e-6 < 0.5 < res["p_greater"] and res["hi"] < 0 and res["n"] == 40
    same = stats.paired_test(before, before)
    assert same["p_less"] == 1.0 and same["median_diff"] == 0.0
    assert np.isnan(stats.paired_test([np.nan], [1.0])["median_diff"])


# --- the summary reads columns through row masks: the same numbers as the row-masked copies ---------


def summary_frame(n: int = 300, n_epochs: int = 4, rng_seed: int = 3) -> pd.DataFrame:
    """A synthetic seeds table with the dtypes of ``stream.SUMMARY_COLUMNS`` (the written table's)."""
    from acslwl_jax.output import stream

    r = np.random.default_rng(rng_seed)
    rows = n * n_epochs
    detect = r.integers(-1, n_epochs, n).astype(np.int32)
    epoch = np.tile(np.arange(n_epochs), n)
    cols = {}
    for c in stream.SUMMARY_COLUMNS:
        if c == "seed":
            v = np.repeat(np.arange(n) + 5, n_epochs)
        elif c == "epoch":
            v = epoch
        elif c in ("detect_epoch", "stop_epoch"):
            v = np.repeat(detect if c == "detect_epoch" else r.integers(-1, n_epochs, n).astype(np.int32), n_epochs)
        elif c == "hv_active":
            v = (epoch > np.repeat(detect, n_epochs)) & (np.repeat(detect, n_epochs) >= 0)
        elif c in ("detected", "reached"):
            v = r.random(rows) < 0.6
        elif c == "related_set":
            v = np.array(["none", "D+BT", "BT", "D+HA+BT"])[r.integers(0, 4, rows)]
        elif c.startswith(("bumps", "steps", "n_latent", "fence_steps", "n_impossible")):
            v = r.integers(0, 40, rows).astype(np.int32)
        else:
            v = (r.standard_normal(rows) * 3 + 1).astype(np.float32)
        cols[c] = v
    return pd.DataFrame(cols)


def _behaviour_of_a_copy(df: pd.DataFrame) -> dict:
    """The summary's behaviour block as it was computed before: on a row-masked copy of the table."""
    import math

    from acslwl_jax.output import tables

    keys = [k for k in tables.BEHAVIOUR_KEYS if k in df.columns]
    out = {k: {"mean": float(df[k].mean()), "sem": float(df[k].std(ddof=1) / math.sqrt(len(df)))
               if len(df) > 1 else 0.0} for k in keys}
    out["floor_dependent"] = [f"mean_cs_{v}" for v in ("D", "HA", "BT", "TVF")] + ["mean_abs_cu"]
    out["reached"] = stats.rate(df.reached.to_numpy())
    return out


def test_behaviour_through_a_mask_equals_the_row_masked_copy():
    from acslwl_jax.output import tables

    seeds = summary_frame()
    r = np.random.default_rng(0)
    masks = [seeds.epoch.to_numpy() == 0, seeds.hv_active.to_numpy(), r.random(len(seeds)) < 0.5,
             np.zeros(len(seeds), bool), np.arange(len(seeds)) == 7]
    for mask in masks:
        assert tables._behaviour(seeds, mask) == _behaviour_of_a_copy(seeds[mask]), mask.sum()
    assert tables._behaviour(seeds) == _behaviour_of_a_copy(seeds)


def test_summarise_run_equals_its_row_masked_copies():
    from acslwl_jax.output import tables

    seeds = summary_frame()
    n = seeds.seed.nunique()
    r = np.random.default_rng(1)
    structure = r.random((n, 4)) < 0.5
    hv, bt = r.random((n, 5, 1, 2, 1)), r.random((n, 2, 2, 1, 1, 2))
    control = seeds[seeds.epoch == 0].reset_index(drop=True)
    out = tables.summarise_run(seeds, hv, bt, structure, None, control)
    first = seeds[seeds.epoch == 0]
    last = seeds[seeds.epoch == seeds.epoch.max()]
    after = last[last.hv_active.to_numpy()]
    assert out["n_seeds"] == n and out["after_n_seeds"] == len(after) > 0
    assert out["before"] == _behaviour_of_a_copy(first)
    assert out["after"] == _behaviour_of_a_copy(after)
    assert out["with_hv_all_epochs"] == _behaviour_of_a_copy(seeds[seeds.hv_active.to_numpy()])
    assert out["per_epoch"] == {int(e): _behaviour_of_a_copy(df) for e, df in seeds.groupby("epoch")}
    assert out["detection_rate_epoch0"] == stats.rate(first.detected.to_numpy())
    assert out["related_sets_epoch0"] == {k: stats.rate(first.related_set.to_numpy() == k)
                                          for k in sorted(first.related_set.unique())}
    assert out["control_no_fence"] == {"detection_rate": stats.rate(control.detected.to_numpy()),
                                       **_behaviour_of_a_copy(control)}
    # the streamed summary reads related_set back as a categorical: the same summary
    cat = tables.summarise_run(seeds.astype({"related_set": "category"}), hv, bt, structure, None, control)
    assert cat == out
    # another row order (the sort-and-pivot paths): the same per-seed numbers (the means sum in row order)
    shuffled = seeds.sample(frac=1.0, random_state=0)
    other = tables.summarise_run(shuffled, hv, bt, structure, None, control)
    for key in ("claims", "convergence", "detection_rate_any_epoch", "related_sets_epoch0"):
        assert other[key] == out[key], key


def _before_after_of_the_sorted_table(seeds: pd.DataFrame, column: str):
    """``before_after`` as it was: the whole table sorted by (seed, epoch), then pivoted."""
    s = seeds.sort_values(["seed", "epoch"])
    n_epochs = int(s.epoch.max()) + 1
    first = s[s.epoch == 0]
    after_epoch = first.detect_epoch.to_numpy() + 1
    has = (first.detect_epoch.to_numpy() >= 0) & (after_epoch < n_epochs)
    wide = s.pivot(index="seed", columns="epoch", values=column).to_numpy(np.float64)
    idx = np.clip(after_epoch, 0, n_epochs - 1)
    return wide[:, 0], np.where(has, wide[np.arange(len(wide)), idx], np.nan)


@pytest.mark.parametrize("column", ["cs_median_BT", "bumps", "reached", "fence_steps"])
def test_before_after_reads_four_columns_and_equals_the_sorted_pivot(column):
    seeds = summary_frame()
    want = _before_after_of_the_sorted_table(seeds, column)
    assert claims.seed_epoch_grid(seeds) == (300, 4)
    shuffled = seeds.sample(frac=1.0, random_state=2)
    holes = seeds.drop(index=[9, 10, 11])  # a seed without its last epochs: NaN in the pivot
    assert claims.seed_epoch_grid(shuffled) is None and claims.seed_epoch_grid(holes) is None
    for table, ref in ((seeds, want), (shuffled, want), (holes, _before_after_of_the_sorted_table(holes, column))):
        got = claims.before_after(table, column)
        for g, w in zip(got, ref, strict=True):
            assert g.dtype == np.float64
            np.testing.assert_array_equal(g, w)
