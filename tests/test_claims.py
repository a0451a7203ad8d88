"""The claims module (SPEC §7, revised) on synthetic tables with known verdicts: each claim holds on
one and fails on another; no data gives 'undetermined'; the final model, not the first epoch with the
HV, is "after"."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from acslwl_jax.output import claims, stats

N = 300  # seeds (claim 3 needs >= 100 {BT, D} seeds)
E = 3  # epochs


def seeds_table(good: bool, rng_seed: int = 0, n: int = N, n_epochs: int = E) -> pd.DataFrame:
    """Per-seed rows of ``n_epochs`` epochs; ``good`` = the paper's claims 1, 5, 6, 7 are true after
    learning (every epoch >= 1 here, so the final and the first epoch with the HV agree)."""
    r = np.random.default_rng(rng_seed)
    rows = []
    for s in range(n):
        for e in range(n_epochs):
            after = e >= 1
            drop = good and after
            rows.append(dict(
                seed=s, epoch=e, detected=(good or s % 3 == 0) if e == 0 else True,
                detect_epoch=0, stop_epoch=-1, hv_active=after, steps=60,
                bumps=(3 if drop else 14) + r.integers(0, 3), fence_steps=(5 if drop else 16) + r.integers(0, 3),
                reached=bool(good or s % 4 == 0),
                surprisal_BT=(0.2 if drop else 1.0) + 0.1 * r.random(),
                surprisal_D=(0.3 if drop else 0.9) + 0.1 * r.random(),
                surprisal_CU=(0.5 if drop else 1.2) + 0.1 * r.random(),
                n_impossible_BT=0, n_impossible_D=0 if drop else int(r.integers(0, 2)), n_impossible_CU=0,
            ))
    return pd.DataFrame(rows)


def structure(good: bool, n: int = N) -> np.ndarray:
    s = np.zeros((n, 4), bool)
    s[:, 2] = True
    s[:, 0] = True if good else (np.arange(n) % 5 < 2)  # bad: 40 % {D, BT} (claim 2 fails, 3 is scored)
    return s


def hv_table(good: bool, n: int = N) -> np.ndarray:
    hv = np.full((n, 5, 11, 2, 2), 0.5)
    hv[:, 1, :, 1, :] = 0.9 if good else 0.3
    hv[:, 2, :, 1, :] = 0.8 if good else 0.6
    hv[:, 0, :, 0, :] = 0.2  # a visited cell
    return hv


def hv_visits(n: int = N) -> np.ndarray:
    v = np.zeros((n, 5, 11, 2, 2))
    v[:, 1, 5, 1, 0] = v[:, 2, 5, 1, 0] = v[:, 0, 5, 0, 0] = 3.0
    return v


def cpt_bt(good: bool, n: int = N, rng_seed: int = 1) -> np.ndarray:
    """P(BT'=1 | BT=b, h); good: the HV = 1 slice adds 0.10 (b = 0) and 0.30 (b = 1), bad: 0.01 (b = 0)."""
    r = np.random.default_rng(rng_seed)
    t = np.zeros((n, 2, 2, 5, 11, 2))
    t[:, 1, 0], t[:, 1, 1] = 0.05, 0.4  # P(BT'=1 | BT=b), h = 0 and h = 1 alike
    noise = 0.02 * r.random((n, 1, 1))
    if good:
        t[:, 1, 0, ..., 1], t[:, 1, 1, ..., 1] = 0.15 + noise, 0.7 + noise
    else:
        t[:, 1, 0, ..., 1], t[:, 1, 1, ..., 1] = 0.06 + noise, 0.7 + noise
    t[:, 0] = 1.0 - t[:, 1]
    return t


def control(good: bool, n: int = N) -> pd.DataFrame:
    return pd.DataFrame({"seed": np.arange(n), "epoch": 0, "detected": np.arange(n) % (50 if good else 2) == 0})


def run(good: bool, after: str = claims.FINAL, **kw) -> dict[int, claims.Claim]:
    args = dict(seeds=seeds_table(good), hv=hv_table(good), cpt_bt=cpt_bt(good), structure=structure(good),
                hv_visits=hv_visits(), control=control(good))
    args.update(kw)
    return {c.id: c for c in claims.evaluate(**args, after=after)}


def test_every_claim_holds_on_the_good_tables():
    for after in claims.AFTER:
        got = run(True, after)
        assert sorted(got) == list(range(8))
        for i, c in got.items():
            assert c.verdict == claims.HOLDS, (i, c)
            assert c.n > 0 and c.name == claims.NAMES[i] and c.after == after


def test_every_claim_fails_on_the_bad_tables():
    got = run(False)
    for i, c in got.items():
        assert c.verdict == claims.FAILS, (i, c)


def test_statistics_and_intervals():
    good = run(True)
    assert good[1].statistic == 1.0 and good[1].lo == pytest.approx(stats.wilson_interval(N, N)[0])
    assert good[0].statistic == pytest.approx(6 / 300) and good[0].hi <= claims.SPECIFICITY_MAX
    assert good[6].statistic == pytest.approx(-11.0, abs=1.0) and good[6].hi < 0
    assert good[5].statistic < 0 and good[5].hi < 0
    assert good[4].lo > claims.BT_EFFECT and good[4].statistic == pytest.approx(0.11, abs=0.01)
    bad = run(False)
    assert bad[2].statistic == pytest.approx(0.4)  # 120 of 300 seeds have {D, BT}
    assert bad[4].statistic == pytest.approx(0.02, abs=0.011)  # b = 0: 0.01 + noise, below 0.05


def _t_interval(values):
    """The Student-t 95 % interval of a mean, from scipy directly."""
    from scipy import stats as st

    v = np.asarray(values, float)
    return st.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=st.sem(v))


def test_claim6_on_the_final_model_fails_where_the_first_epoch_with_the_hv_holds():
    """The issue's run: the first epoch with the HV bumps less than epoch 0 and the final model more.
    The claims (after = final) fail claim 6; claims_first (after = first) holds it. The final epoch is
    the convergence epoch where the seed converged (its later rows must not count) and the last one
    where it did not."""
    r = np.random.default_rng(5)
    n, n_epochs = 80, 5
    stop = np.where(np.arange(n) % 2 == 0, 3, -1)  # half converge at the end of epoch 3
    rows = []
    for s in range(n):
        for e in range(n_epochs):
            final = e == (stop[s] if stop[s] >= 0 else n_epochs - 1)
            bumps = 14 if e == 0 else 7 if e == 1 else 27 if final else 100 if e == 4 else 20
            rows.append(dict(seed=s, epoch=e, detect_epoch=0, stop_epoch=stop[s], hv_active=e >= 1,
                             bumps=bumps + int(r.integers(0, 3)), fence_steps=bumps + int(r.integers(0, 3)),
                             detected=True, reached=False, related_set="D+BT"))
    seeds = pd.DataFrame(rows)
    final, first = claims.claim6(seeds, claims.FINAL), claims.claim6(seeds, claims.FIRST)
    assert final.verdict == claims.FAILS and first.verdict == claims.HOLDS
    b, a = claims.before_after(seeds, "bumps", claims.FINAL)
    wide = seeds.pivot(index="seed", columns="epoch", values="bumps").to_numpy(float)
    idx = np.where(stop >= 0, stop, n_epochs - 1)
    np.testing.assert_array_equal(a, wide[np.arange(n), idx])  # epoch 3 or 4, never epoch 4 after stopping
    assert final.statistic == pytest.approx(float(np.mean(a - b)))
    assert (final.lo, final.hi) == pytest.approx(_t_interval(a - b))
    assert first.statistic == pytest.approx(float(np.mean(wide[:, 1] - wide[:, 0])))
    # through the run summary: claims (final) and claims_first (first), each entry tagged
    from acslwl_jax.output import tables

    s_ = np.zeros((n, 4), bool)
    s_[:, [0, 2]] = True
    summary = tables.summarise_run(seeds, np.full((n, 5, 11, 2, 2), 0.5), cpt_bt(True, n), s_)
    c6 = {key: next(c for c in summary[key] if c["id"] == 6) for key in ("claims", "claims_first")}
    assert (c6["claims"]["verdict"], c6["claims"]["after"]) == ("fails", "final")
    assert (c6["claims_first"]["verdict"], c6["claims_first"]["after"]) == ("holds", "first")
    assert summary["after"]["bumps"]["mean"] == pytest.approx(float(a.mean()))  # "after" = final, as the claims
    assert summary["after_first"]["bumps"]["mean"] == pytest.approx(float(wide[:, 1].mean()))


def _claim5_table(diff_before_after, n_impossible_after=0):
    """A seeds table (2 epochs) whose surprisal_{BT,D,CU} (and, for the old rule, cs_median_*) change
    by the given per-seed differences between epoch 0 (value 1.0) and epoch 1."""
    d = np.asarray(diff_before_after, float)
    n = len(d)
    cols = {"seed": np.repeat(np.arange(n), 2), "epoch": np.tile([0, 1], n), "detect_epoch": 0,
            "stop_epoch": -1, "steps": 60, "hv_active": np.tile([False, True], n)}
    for v in claims.CLAIM5_TARGETS:
        values = np.stack([np.full(n, 1.0), 1.0 + d], axis=1).ravel()
        cols[f"surprisal_{v}"] = values.astype(np.float32)
        cols[f"cs_median_{v}"] = values.astype(np.float32)
        cols[f"n_impossible_{v}"] = np.stack([np.zeros(n, int), np.full(n, n_impossible_after)], axis=1).ravel()
    return pd.DataFrame(cols)


def test_claim5_a_quantised_median_drop_with_a_mean_rise_does_not_hold():
    """The issue's claim 5: 578 of 1,024 seeds share a difference of -0.00087 (a quantised median), 300
    are ties and 146 rise by 0.08, so the mean difference is +0.011: it must not hold (the old rule, a
    Wilcoxon test on the medians, said it held)."""
    d = np.r_[np.full(578, -0.00087), np.zeros(300), np.full(146, 0.08)]
    c = claims.claim5(_claim5_table(d))
    assert c.verdict == claims.FAILS, c
    assert c.statistic == pytest.approx(d.mean(), rel=1e-3) and c.statistic > 0 and c.n == 1024
    # the median difference is the quantised value and the one-sided Wilcoxon would call it a drop
    t = stats.paired_test(np.ones(1024), 1.0 + d)
    assert t["median_diff"] == pytest.approx(-0.00087) and t["p_less"] < 0.05


def test_claim5_needs_a_ten_percent_drop_and_no_more_impossible_outcomes():
    r = np.random.default_rng(2)
    big = -0.3 + 0.01 * r.standard_normal(200)
    assert claims.claim5(_claim5_table(big)).verdict == claims.HOLDS
    small = -0.05 + 0.01 * r.standard_normal(200)  # significant, but 5 % of the before mean
    assert claims.claim5(_claim5_table(small)).verdict == claims.FAILS
    # the surprisal drops but more outcomes are impossible after learning (all pairs: +1)
    more = claims.claim5(_claim5_table(big, n_impossible_after=1))
    assert more.verdict == claims.FAILS and "impossible +1" in more.measure


def test_a_round_off_difference_is_a_tie():
    """float32 round-off (-2.4e-7) is no drop: a tie in the paired test and no verdict of claim 5."""
    d = np.full(125, -2.4e-7)
    t = stats.paired_test(np.ones(125), 1.0 + d, tie_tol=claims.ROUND_OFF)
    assert t["n_ties"] == 125 and t["mean_diff"] == 0.0 and t["p_less"] == 1.0
    c = claims.claim5(_claim5_table(d))
    assert c.verdict == claims.UNDETERMINED and "degenerate" in c.measure and c.statistic == 0.0
    np.testing.assert_array_equal(stats.paired_differences([1.0, 1.0], [1.0 + 2.4e-7, 1.2], claims.ROUND_OFF),
                                  [0.0, pytest.approx(0.2)])


@pytest.mark.parametrize("k, n, verdict", [(14, 4096, claims.UNDETERMINED), (200, 4096, claims.UNDETERMINED),
                                           (99, 300, claims.UNDETERMINED), (500, 4096, claims.HOLDS)])
def test_claim3_is_undetermined_on_a_rare_subpopulation(k, n, verdict):
    """Claim 3 needs >= 100 seeds and >= 10 % of the seeds with {BT, D} (14 of 4,096: undetermined)."""
    s = np.zeros((n, 4), bool)
    s[:, 2] = True
    s[:k, 0] = True
    c = claims.claim3(hv_table(True, n), s, hv_visits(n))
    assert c.verdict == verdict and c.n == k
    assert c.statistic == 1.0  # the statistic is reported either way


def test_an_unvisited_cell_that_is_not_one_half_raises():
    hv = hv_table(True)
    hv[:, 4, :, 1, :] = 0.7  # never visited, yet not 0.5: an engine bug, not a verdict
    with pytest.raises(claims.ImplementationCheckError, match="never-visited"):
        run(True, hv=hv)
    # without visit counts the check is skipped
    assert run(True, hv=hv, hv_visits=None)[3].verdict == claims.HOLDS


def test_claim0_needs_an_upper_bound_of_ten_percent():
    def c0(k, n=1024):
        return claims.claim0(pd.DataFrame({"seed": np.arange(n), "epoch": 0, "detected": np.arange(n) < k}))

    assert c0(80).verdict == claims.HOLDS and c0(80).hi <= 0.10  # 7.8 %, upper bound 9.6 %
    assert c0(95).verdict == claims.FAILS  # 9.3 %, upper bound above 0.10
    assert c0(461).verdict == claims.FAILS  # 45 %: the old rule (upper bound < 0.5) held it


def test_claim4_is_the_median_difference_above_the_effect_size():
    n = 200
    s = np.zeros((n, 4), bool)
    s[:, 2] = True
    t = cpt_bt(True, n)
    small = 0.01 + 0.005 * np.random.default_rng(3).random((n, 1, 1))
    t[:, 1, 0, ..., 1] = t[:, 1, 0, ..., 0] + small  # b = 0: every seed's difference is about 0.0125 > 0
    t[:, 0] = 1.0 - t[:, 1]
    c = claims.claim4(t, s)
    assert c.verdict == claims.FAILS  # the old rule ("> 0 in more than half the seeds") held it
    assert c.statistic == pytest.approx(np.median(small), abs=1e-9) and c.n == n
    t[:, 1, 0, ..., 1] = t[:, 1, 0, ..., 0] + 0.01  # all exactly equal: a degenerate interval
    t[:, 0] = 1.0 - t[:, 1]
    assert claims.claim4(t, s).verdict == claims.UNDETERMINED


def test_degenerate_intervals_and_no_data_are_undetermined():
    seeds = seeds_table(True)
    # every seed bumps exactly 5 less: the interval is [-5, -5] over n > 1 seeds
    seeds["bumps"] = np.where(seeds.epoch == 0, 14, 9)
    seeds["fence_steps"] = np.where(seeds.epoch == 0, 16, 5) + np.arange(len(seeds)) % 3
    c = claims.claim6(seeds)
    assert c.verdict == claims.UNDETERMINED and c.lo == c.hi == -5.0 and "degenerate" in c.measure
    assert claims.decide(True, 0.0, 1.0, 0) == (claims.UNDETERMINED, "no data")
    assert claims.decide(True, None, 1.0, 5)[0] == claims.UNDETERMINED
    assert claims.decide(False, 0.1, 0.1, 1) == (claims.FAILS, "")  # one seed: a point is its own interval


def test_missing_data_is_undetermined():
    got = run(True, control=None)
    assert got[0].verdict == claims.UNDETERMINED
    none = np.zeros((N, 4), bool)
    no_hv = seeds_table(True).assign(detect_epoch=-1)
    got = run(True, structure=none, seeds=no_hv)
    for i in (3, 4, 5, 6, 7):
        assert got[i].verdict == claims.UNDETERMINED, i
    assert got[2].verdict == claims.FAILS


def test_a_stop_epoch_picked_for_its_few_bumps_is_caught_by_the_replays():
    """The search's trial that "learned to detour" (issue 25): the stop rule fires after an epoch that met
    the fence little, so the convergence epoch bumps less than the frozen final model does on its later,
    fresh episodes. Claim 6 holds on the convergence epoch (claims) and fails on the last epoch
    (claims_last); convergence()["stop_selection"] gives the gap, replays - convergence epoch."""
    r = np.random.default_rng(11)
    n, n_epochs = 120, 6
    stop = np.where(np.arange(n) % 3 == 0, -1, 2 + np.arange(n) % 2)  # 2/3 converge at epoch 2 or 3
    rows, gap = [], []
    for s in range(n):
        replays = []
        for e in range(n_epochs):
            at_stop = e == stop[s]
            bumps = 14 if e == 0 else 4 if at_stop else 22
            bumps += int(r.integers(0, 3))
            if stop[s] >= 0 and e > stop[s]:
                replays.append(bumps)
            if at_stop:
                b_stop = bumps
            rows.append(dict(seed=s, epoch=e, detect_epoch=0, stop_epoch=stop[s], hv_active=e >= 1, bumps=bumps,
                             fence_steps=bumps, detected=True, reached=e == 0 or at_stop, related_set="D+BT"))
        if replays:
            gap.append(np.mean(replays) - b_stop)
    seeds = pd.DataFrame(rows)
    final, last = claims.claim6(seeds, claims.FINAL), claims.claim6(seeds, claims.LAST)
    assert final.verdict == claims.HOLDS and last.verdict == claims.FAILS
    b, a = claims.before_after(seeds, "bumps", claims.LAST)
    wide = seeds.pivot(index="seed", columns="epoch", values="bumps").to_numpy(float)
    np.testing.assert_array_equal(a, wide[:, -1])
    assert claims.claim7(seeds, claims.FINAL).verdict == claims.HOLDS
    assert claims.claim7(seeds, claims.LAST).verdict == claims.FAILS
    sel = claims.convergence(seeds)["stop_selection"]
    assert sel["n"] == int((stop >= 0).sum()) == len(gap)
    assert sel["bumps"]["value"] == pytest.approx(float(np.mean(gap)))
    assert (sel["bumps"]["lo"], sel["bumps"]["hi"]) == pytest.approx(_t_interval(np.asarray(gap)))
    assert sel["bumps"]["lo"] > 0 and sel["reached"]["hi"] < 0
    # through the run summary: claims_last beside claims, tagged after = last
    from acslwl_jax.output import tables

    s_ = np.zeros((n, 4), bool)
    s_[:, [0, 2]] = True
    summary = tables.summarise_run(seeds, np.full((n, 5, 11, 2, 2), 0.5), cpt_bt(True, n), s_)
    c6 = {key: next(c for c in summary[key] if c["id"] == 6) for key in ("claims", "claims_last")}
    assert (c6["claims"]["verdict"], c6["claims_last"]["verdict"], c6["claims_last"]["after"]) == (
        "holds", "fails", "last")
    # no seed converged before the last epoch: no replays, no check
    assert claims.convergence(seeds.assign(stop_epoch=-1))["stop_selection"] is None


def test_claim_columns():
    final = claims.as_records(list(run(True).values()))
    first = claims.as_records(list(run(False, claims.FIRST).values()))
    cols = claims.claim_columns(final, first)
    assert cols["claim1_verdict"] == "holds" and cols["claim1_stat"] == 1.0
    assert cols["claim1_first_verdict"] == "fails"
    assert set(cols) == {f"claim{i}_{k}" for i in range(8) for k in ("verdict", "stat", "lo", "hi", "first_verdict")}
    assert set(claims.claim_columns(final)) == {f"claim{i}_{k}" for i in range(8) for k in ("verdict", "stat", "lo",
                                                                                             "hi")}
    side = claims.side_by_side(final, first)
    assert list(side.columns) == ["id", "name", "final", "first"] and side.final[1].startswith("holds: 1")
    last = claims.as_records(list(run(False, claims.LAST).values()))
    cols = claims.claim_columns(final, first, last)
    assert cols["claim1_last_verdict"] == "fails" and cols["claim1_first_verdict"] == "fails"
    assert list(claims.side_by_side(final, first, last).columns) == ["id", "name", "final", "first", "last"]


def _curve_table():
    """6 seeds x 5 epochs with hand-set bumps, reach and convergence epochs."""
    bumps = np.array([[10, 9, 8, 7, 6],      # improves in each of the last 3 epochs (2, 3, 4)
                      [10, 20, 9, 9, 9],     # converged at epoch 2: its frozen model bumps 9 < 10 after
                      [10, 1, 1, 10, 1],     # epoch 3 equals epoch 0: not improved
                      [0, 0, 0, 0, 0],       # no bump in epoch 0: cannot improve
                      [5, 6, 4, 4, 4],       # converged at epoch 1 (still learning in epochs 0-1)
                      [12, 30, 40, 50, 60]])  # never converges, gets worse
    stop = np.array([-1, 2, -1, -1, 1, -1])
    reached = bumps < 5
    n, e = bumps.shape
    seeds = pd.DataFrame({"seed": np.repeat(np.arange(n), e), "epoch": np.tile(np.arange(e), n),
                          "bumps": bumps.ravel(), "reached": reached.ravel(), "stop_epoch": np.repeat(stop, e),
                          "detect_epoch": 0})
    return seeds, bumps, stop, reached


def test_convergence_and_learning_curve_fields():
    seeds, bumps, stop, reached = _curve_table()
    conv = claims.convergence(seeds)
    assert conv["converged_share"]["k"] == 2 and conv["converged_share"]["n"] == 6
    assert conv["converged_share"]["rate"] == pytest.approx(2 / 6)
    assert (conv["converged_share"]["lo"], conv["converged_share"]["hi"]) == pytest.approx(stats.wilson_interval(2, 6))
    assert conv["not_converged_share"]["k"] == 4 and "stopped_share" not in conv
    assert conv["median_epochs"] == 5.0 and conv["median_epochs_converged"] == 2.5  # 3 and 2 epochs
    curve = claims.learning_curve(seeds)
    assert [row["epoch"] for row in curve["epochs"]] == list(range(5))
    for e, row in enumerate(curve["epochs"]):
        assert row["bumps"]["mean"] == pytest.approx(bumps[:, e].mean())
        assert (row["bumps"]["lo"], row["bumps"]["hi"]) == pytest.approx(_t_interval(bumps[:, e]))
        assert row["reached"] == stats.rate(reached[:, e])
        assert row["still_learning"]["k"] == int(np.sum((stop < 0) | (stop >= e)))
    assert [row["still_learning"]["k"] for row in curve["epochs"]] == [6, 6, 5, 4, 4]
    imp = curve["improved_share"]
    assert imp["window"] == [2, 3, 4] and imp["k"] == 3 and imp["n"] == 6  # seeds 0, 1 and 4
    # shuffled rows (the pivot path): the same curve
    assert claims.learning_curve(seeds.sample(frac=1.0, random_state=1)) == curve
    # two epochs: the window is epoch 1 alone; one epoch: no improved_share
    assert claims.learning_curve(seeds[seeds.epoch < 2])["improved_share"]["window"] == [1]
    assert claims.learning_curve(seeds[seeds.epoch == 0])["improved_share"] is None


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
    final = np.where(seeds.stop_epoch >= 0, seeds.stop_epoch, seeds.epoch.max())
    has = (seeds.detect_epoch >= 0) & (final > seeds.detect_epoch)
    after = seeds[(seeds.epoch == final) & has]  # each seed's final epoch with the HV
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
    for key in ("claims", "claims_first", "convergence", "learning_curve", "detection_rate_any_epoch",
                "related_sets_epoch0"):
        assert other[key] == out[key], key


def _before_after_of_the_sorted_table(seeds: pd.DataFrame, column: str, after: str):
    """``before_after`` written plainly: the whole table sorted by (seed, epoch), then pivoted; after =
    ``detect_epoch + 1`` (first), the convergence epoch, else the last one (final), or the last (last)."""
    s = seeds.sort_values(["seed", "epoch"])
    n_epochs = int(s.epoch.max()) + 1
    first = s[s.epoch == 0]
    detect = first.detect_epoch.to_numpy()
    stop = first.stop_epoch.to_numpy()
    after_epoch = {"first": detect + 1, "last": np.full_like(detect, n_epochs - 1),
                   "final": np.where(stop >= 0, stop, n_epochs - 1)}[after]
    has = (detect >= 0) & (after_epoch > detect) & (after_epoch < n_epochs)
    wide = s.pivot(index="seed", columns="epoch", values=column).to_numpy(np.float64)
    idx = np.clip(after_epoch, 0, n_epochs - 1)
    return wide[:, 0], np.where(has, wide[np.arange(len(wide)), idx], np.nan)


@pytest.mark.parametrize("after", claims.AFTER)
@pytest.mark.parametrize("column", ["surprisal_BT", "bumps", "reached", "fence_steps"])
def test_before_after_reads_five_columns_and_equals_the_sorted_pivot(column, after):
    seeds = summary_frame()
    want = _before_after_of_the_sorted_table(seeds, column, after)
    assert claims.seed_epoch_grid(seeds) == (300, 4)
    shuffled = seeds.sample(frac=1.0, random_state=2)
    holes = seeds.drop(index=[9, 10, 11])  # a seed without its last epochs: NaN in the pivot
    assert claims.seed_epoch_grid(shuffled) is None and claims.seed_epoch_grid(holes) is None
    for table, ref in ((seeds, want), (shuffled, want),
                       (holes, _before_after_of_the_sorted_table(holes, column, after))):
        got = claims.before_after(table, column, after)
        for g, w in zip(got, ref, strict=True):
            assert g.dtype == np.float64
            np.testing.assert_array_equal(g, w)
        rows = claims.after_rows(table, after)  # the same epochs as row masks, in table order
        kept = table[rows].sort_values("seed")
        np.testing.assert_array_equal(kept[column].to_numpy(np.float64), got[1][np.isfinite(got[1])])
