"""Comparing two configurations (acslwl_jax.compare, acslwl-compare) on synthetic runs whose
difference is known, and the paired test's headline when the median is degenerate."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from test_aggregate import hand_wilson

import acslwl_jax as ax
from acslwl_jax import cli
from acslwl_jax.output import stats, store
from acslwl_jax.output.tables import SEED_COLUMNS

N = 200


def synthetic_seeds(n=N, detected=40, bump_base=10.0, n_epochs=2, reached=0):
    """n seeds x n_epochs; the first ``detected`` seeds detect in epoch 0 (related set D+BT, the
    others none); bumps = bump_base + seed % 5 in every epoch; the first ``reached`` seeds reach."""
    rows = []
    for s in range(n):
        for e in range(n_epochs):
            row = {c: 0 for c in SEED_COLUMNS}
            row.update(seed=s, epoch=e, epoch_active=True, hv_active=e > 0 and s < detected,
                       detected=e == 0 and s < detected, related_set="D+BT" if e == 0 and s < detected else "none",
                       structure_set="D+BT" if s < detected else "none", bumps=bump_base + s % 5,
                       reached=s < reached, steps=100, detect_epoch=0 if s < detected else -1,
                       stop_epoch=1 if s < detected else -1)
            rows.append(row)
    return pd.DataFrame(rows)[list(SEED_COLUMNS)]


def claim(cid, verdict, stat, lo, hi, n, measure="share of seeds (Wilson 95 %)"):
    return {"id": cid, "name": f"claim {cid}", "verdict": verdict, "statistic": stat, "lo": lo, "hi": hi,
            "n": n, "measure": measure}


def summary(claims):
    return {"n_seeds": N, "claims": claims}


def write_run(path, seeds, claims):
    path.mkdir(parents=True)
    seeds.to_parquet(path / "seeds.parquet")
    (path / "summary.json").write_text(json.dumps(summary(claims)))
    (path / "DONE").write_text(json.dumps({"files": store.manifest(path)}))  # read paths check it
    return path


def newcombe(k1, n1, k2, n2):
    """Newcombe's hybrid score interval of p2 - p1 (his method 10), written out from Wilson bounds."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = hand_wilson(k1, n1)
    l2, u2 = hand_wilson(k2, n2)
    d = p2 - p1
    return d - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2), d + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2)


def test_a_known_difference_is_found_with_its_interval():
    a = synthetic_seeds(detected=40, bump_base=10.0)
    b = synthetic_seeds(detected=160, bump_base=5.0)
    ca = [claim(1, "fails", 0.2, 0.15, 0.26, N), claim(6, "fails", 0.5, 0.1, 0.9, N, "mean paired difference")]
    cb = [claim(1, "holds", 0.8, 0.74, 0.85, N), claim(6, "holds", -2.0, -2.4, -1.6, N, "mean paired difference")]
    df = ax.compare(a, b, labels=["A", "B"])
    df_runs = df.set_index("metric")
    assert list(df.columns[:3]) == ["a_label", "b_label", "metric"]
    det = df_runs.loc["detected, epoch 0"]
    assert det.a == pytest.approx(0.2) and det.b == pytest.approx(0.8) and det["diff"] == pytest.approx(0.6)
    assert (det.diff_lo, det.diff_hi) == pytest.approx(newcombe(40, N, 160, N), abs=1e-9)
    assert det.diff_lo > 0 and det.test == "Fisher exact" and det.p < 1e-20
    bumps = df_runs.loc["bumps, epoch 1"]
    assert bumps["diff"] == pytest.approx(-5.0) and bumps.diff_lo < -5.0 < bumps.diff_hi < 0
    assert bumps.test == "Welch t" and bumps.p < 1e-20
    assert df_runs.loc["related set = D+BT, epoch 0"]["diff"] == pytest.approx(0.6)
    assert df_runs.loc["final structure = none"]["diff"] == pytest.approx(-0.6)
    assert df_runs.loc["reached, epoch 0"].p == 1.0  # nobody reaches in either

    # claims: from the runs' summaries (sweep rows cannot carry them; directories and RunResults can)
    from acslwl_jax.output.compare import Sample, compare_samples

    dc = compare_samples(Sample("A", a, summary(ca)), [Sample("B", b, summary(cb))]).set_index("metric")
    c1 = dc.loc["claim 1: claim 1"]
    assert (c1.verdict_a, c1.verdict_b) == ("fails", "holds") and c1.test == "Fisher exact"
    assert c1["diff"] == pytest.approx(0.6)
    c6 = dc.loc["claim 6: claim 6"]
    se = math.hypot(0.8 / (2 * 1.959963984540054), 0.8 / (2 * 1.959963984540054))
    assert c6["diff"] == pytest.approx(-2.5) and c6.diff_lo == pytest.approx(-2.5 - 1.959963984540054 * se)
    assert c6.test.startswith("z")
    # Holm over every test of the table: never below the raw p, and the largest raw p stays the largest
    p, holm = dc.p.to_numpy(float), dc.p_holm.to_numpy(float)
    ok = np.isfinite(p)
    assert np.all(holm[ok] >= p[ok] - 1e-15)
    from statsmodels.stats.multitest import multipletests

    np.testing.assert_allclose(holm[ok], multipletests(p[ok], method="holm")[1])


def test_no_difference_is_no_difference():
    a = synthetic_seeds(detected=40)
    df = ax.compare(a, a.copy(), labels=["A", "A again"])
    assert np.allclose(df["diff"], 0.0)
    assert (df.diff_lo <= 0).all() and (df.diff_hi >= 0).all()
    assert (df.p == 1.0).all() and (df.p_holm == 1.0).all()
    text = ax.format_comparison(df)
    assert "A = A" in text and "B = A again" in text and "detected, epoch 0" in text


def test_compare_reads_run_directories_and_the_cli_prints_the_table(tmp_path, capsys):
    a = write_run(tmp_path / "a", synthetic_seeds(detected=40), [claim(1, "fails", 0.2, 0.15, 0.26, N)])
    b = write_run(tmp_path / "b", synthetic_seeds(detected=160), [claim(1, "holds", 0.8, 0.74, 0.85, N)])
    df = ax.compare(a, b)
    assert set(df.a_label) == {str(a)} and "claim 1: claim 1" in set(df.metric)
    cli.compare([str(a), str(b), "--csv", str(tmp_path / "t.csv")])
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("detected, epoch 0"))
    assert "20.0" in line and "80.0" in line and "+60.0" in line and "Fisher exact" in line
    assert "claim 1" in out and "fails" in out and "holds" in out and "p (Holm)" in out
    assert len(pd.read_csv(tmp_path / "t.csv")) == len(df)
    with pytest.raises(SystemExit) as exit_:
        cli.compare([str(a), str(tmp_path / "missing")])
    assert exit_.value.code == 2
    assert "not a finished run" in capsys.readouterr().err


def test_sweep_rows_of_one_job_each(tmp_path):
    from test_aggregate import make_job

    # two configurations (the same one twice would count once: the same numbers again)
    make_job(tmp_path / "x=1", overrides=["x.k=1"], seeds=synthetic_seeds(detected=40))
    make_job(tmp_path / "x=2", overrides=["x.k=2"], seeds=synthetic_seeds(detected=160))
    runs = ax.load_sweep(tmp_path)
    df = ax.compare(runs[runs.job == "x=1"], runs[runs.job == "x=2"])
    assert df.set_index("metric").loc["detected, epoch 0"]["diff"] == pytest.approx(0.6)
    with pytest.raises(ValueError, match="2 jobs"):
        ax.compare(runs, runs[runs.job == "x=2"])
    whole = ax.compare_sweep(tmp_path, baseline="x=2")
    assert set(whole.a_label) == {"x=2"} and set(whole.b_label) == {"x=1"}


def test_two_proportions_and_means_edge_cases():
    same = stats.two_proportions(0, 10, 0, 10)
    assert same["diff"] == 0.0 and same["p"] == 1.0 and same["lo"] < 0 < same["hi"]
    assert math.isnan(stats.two_proportions(1, 0, 1, 10)["diff"])
    const = stats.two_means([3.0, 3.0, 3.0], [5.0, 5.0])
    assert const["diff"] == 2.0 and const["lo"] == const["hi"] == 2.0 and const["p"] == 0.0
    assert math.isnan(stats.two_means([1.0], [1.0, 2.0])["p"])
    # two quantised claim statistics (lo = hi): a difference, but nothing to test it with
    flat = stats.two_estimates(0.19, 0.19, 0.19, 0.31, 0.31, 0.31)
    assert flat["diff"] == pytest.approx(0.12) and math.isnan(flat["p"]) and math.isnan(flat["lo"])


def test_paired_test_reports_the_mean_where_the_median_is_degenerate():
    """Most seeds do not change (median 0 [0, 0]) while a few change a lot (mean 15.4): the headline
    must be the mean with its interval, not the degenerate median."""
    before = np.zeros(100)
    after = np.zeros(100)
    after[:11] = 140.0  # mean difference 15.4
    res = stats.paired_test(before, after)
    assert (res["median_diff"], res["lo"], res["hi"]) == (0.0, 0.0, 0.0)
    assert res["median_degenerate"] and res["headline"] == "mean"
    assert res["diff"] == pytest.approx(15.4) and res["diff_lo"] > 0 and res["diff_hi"] > res["diff"]
    assert (res["mean_lo"], res["mean_hi"]) == (res["diff_lo"], res["diff_hi"])
    regular = stats.paired_test(np.zeros(50), np.linspace(1, 2, 50))
    assert not regular["median_degenerate"] and regular["headline"] == "median"
    assert regular["diff"] == regular["median_diff"]


def test_the_second_hv_is_compared_when_both_runs_have_one():
    from acslwl_jax.output.compare import Sample, compare_samples

    a, b = synthetic_seeds(detected=40), synthetic_seeds(detected=40)

    def two(k):
        return {"claims": [], "second_hv": {"added_rate": {"rate": k / N, "lo": 0.0, "hi": 1.0, "k": k, "n": N},
                                            "structure_sets": {}}}

    df = compare_samples(Sample("A", a, two(50)), [Sample("B", b, two(150))]).set_index("metric")
    row = df.loc["second HV added (em.max_hidden=2)"]
    assert row["diff"] == pytest.approx(100 / N) and row.test == "Fisher exact"
    assert (row.diff_lo, row.diff_hi) == pytest.approx(newcombe(50, N, 150, N), abs=1e-9)
    one = compare_samples(Sample("A", a, {"claims": []}), [Sample("B", b, two(150))])
    assert "second HV added (em.max_hidden=2)" not in set(one.metric)
