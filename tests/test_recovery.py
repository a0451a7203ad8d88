"""Model-world runs are scored against the known truth (output/recovery.py, SPEC §7): detection size or
power, the related set and the learned HV table; the detour claims are not scored there."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from acslwl_jax.output import claims, recovery, stats

BT_D = np.array([True, False, True, False])


def _truth(latent: bool) -> recovery.WorldTruth:
    hv = np.zeros((5, 11, 2, 2))
    if latent:
        hv[1:3, :, 0, :] = 0.5  # L active where D in {1, 2} and BT = 0
    return recovery.WorldTruth(BT_D.copy() if latent else np.zeros(4, bool), hv, 0.05)


def _seeds(detected: np.ndarray) -> pd.DataFrame:
    n = len(detected)
    return pd.DataFrame({"seed": np.repeat(np.arange(n), 2), "epoch": np.tile([0, 1], n),
                         "detected": np.stack([detected, np.zeros(n, bool)], axis=1).ravel()})


def test_hv_table_error_is_visit_weighted_over_the_visited_states():
    truth = _truth(True)
    hv = np.full((2, 5, 11, 2, 2), 0.5)
    hv[0, 1, :, 0, :] = 0.6  # seed 0: 0.1 off where L is active (0.5), exact 0.5 elsewhere
    hv[1, 3, :, 1, :] = 0.1  # seed 1: 0.1 where the truth is 0 (visited), 0.5 elsewhere
    visits = np.zeros((2, 5, 11, 2, 2))
    visits[0, 1, 5, 0, 0], visits[0, 4, 5, 1, 0] = 3.0, 1.0  # truth 0.5 (3 visits) and 0 (1 visit)
    visits[1, 3, 5, 1, 0] = 2.0
    learned, uninformed = recovery.hv_table_error(hv, visits, truth.hv)
    np.testing.assert_allclose(learned, [(3 * 0.1 + 1 * 0.5) / 4, 0.1])
    np.testing.assert_allclose(uninformed, [(3 * 0.0 + 1 * 0.5) / 4, 0.5])
    none = recovery.hv_table_error(hv, np.zeros_like(visits), truth.hv)
    assert np.isnan(none[0]).all() and np.isnan(none[1]).all()  # no visited state: no error


def test_recovery_with_a_latent_scores_power_related_set_and_table():
    r = np.random.default_rng(0)
    n = 200
    truth = _truth(True)
    structure = np.zeros((n, 4), bool)
    structure[:150] = BT_D  # 75 % recover {D, BT}
    structure[150:, 2] = True  # the others {BT}
    detected = np.arange(n) < 180
    learned = 0.1 + 0.02 * r.random(n)
    uninformed = 0.3 + 0.02 * r.random(n)
    got = {c.id: c for c in recovery.evaluate(_seeds(detected), structure, truth, (learned, uninformed))}
    assert got["size"].verdict == claims.UNDETERMINED and "not applicable" in got["size"].measure
    assert got["power"].verdict == claims.HOLDS and got["power"].statistic == pytest.approx(0.9)
    assert got["related_set"].verdict == claims.HOLDS and got["related_set"].statistic == pytest.approx(0.75)
    t = got["hv_table"]
    assert t.verdict == claims.HOLDS and t.n == 150  # the seeds with the true structure only
    assert t.statistic == pytest.approx(learned[:150].mean())
    # a table no better than the uninformed one fails
    worse_table = uninformed + 0.05 + 0.01 * r.random(n)
    worse = {c.id: c for c in recovery.evaluate(_seeds(detected), structure, truth, (worse_table, uninformed))}
    assert worse["hv_table"].verdict == claims.FAILS
    # few detections: power fails; wrong structures: the related set fails
    wrong = structure.copy()
    wrong[:110, 0] = False  # only 40 of 200 seeds keep {D, BT}
    low = {c.id: c for c in recovery.evaluate(_seeds(np.arange(n) < 60), wrong, truth, None)}
    assert low["power"].verdict == claims.FAILS and low["related_set"].verdict == claims.FAILS
    assert low["hv_table"].verdict == claims.UNDETERMINED


def test_recovery_without_a_latent_scores_the_size():
    n = 1024
    truth = _truth(False)
    none = np.zeros((n, 4), bool)
    ok = {c.id: c for c in recovery.evaluate(_seeds(np.arange(n) < 60), none, truth, None)}
    assert ok["size"].verdict == claims.HOLDS and ok["size"].hi == pytest.approx(stats.wilson_interval(60, n)[1])
    assert ok["power"].verdict == claims.UNDETERMINED and ok["hv_table"].verdict == claims.UNDETERMINED
    assert ok["related_set"].verdict == claims.HOLDS  # no HV added: the empty truth recovered
    bad = {c.id: c for c in recovery.evaluate(_seeds(np.arange(n) < 870), none | (np.arange(n) < 870)[:, None],
                                              truth, None)}
    assert bad["size"].verdict == claims.FAILS and bad["related_set"].verdict == claims.FAILS
    rec = recovery.truth_record(truth)
    assert rec["related_set"] == "none" and not rec["has_latent"]
    back = recovery.from_record(rec)
    np.testing.assert_array_equal(back.children, truth.children) and np.testing.assert_array_equal(back.hv, truth.hv)


@pytest.mark.parametrize("effect", [0.0, 1.0])
def test_a_model_world_run_is_scored_by_recovery_not_by_the_detour_claims(effect):
    """Through the API: summary["recovery"] against the world's own truth; no detour claims."""
    from acslwl_jax import api
    from acslwl_jax.cli import format_summary

    res = api.run(overrides=["experiment.n_seeds=32", "experiment.t_max=20", "experiment.max_epochs=2",
                             "env.kind=model_world", f"world.effect={effect}", "em.max_iters=5",
                             "output.trace_seeds=0", "output.progress=false"])
    s = res.summary
    assert s["claims"] == [] and s["claims_first"] == []
    got = {r["id"]: r for r in s["recovery"]}
    assert list(got) == ["size", "power", "related_set", "hv_table"]
    assert s["world_truth"]["related_set"] == ("D+BT" if effect else "none")
    applicable = ("power", "hv_table") if effect else ("size",)
    assert got["size" if effect else "power"]["verdict"] == claims.UNDETERMINED
    first = res.seeds[res.seeds.epoch == 0]
    rate = stats.rate(first.detected.to_numpy())
    assert got["power" if effect else "size"]["statistic"] == pytest.approx(rate["rate"])
    truth = np.asarray(res.cpts["structure"], bool) == np.asarray(s["world_truth"]["children"])[None, :]
    assert got["related_set"]["statistic"] == pytest.approx(truth.all(axis=1).mean())
    for rid in applicable:
        assert got[rid]["n"] > 0
    text = format_summary(s, res.info, "out")
    assert "recovery of the known truth" in text and "claims (after" not in text


def test_streamed_and_sharded_model_world_runs_give_the_same_recovery(tmp_path):
    """experiment.chunk_size > 0 (StreamWriter) and seed-range shards merged by the aggregator score the
    same truth as one in-memory run."""
    from acslwl_jax import api
    from acslwl_jax.output import aggregate

    base = ["experiment.t_max=20", "experiment.max_epochs=2", "env.kind=model_world", "world.effect=1.0",
            "em.max_iters=5", "output.trace_seeds=0", "output.progress=false"]
    whole = api.run(overrides=[*base, "experiment.n_seeds=64"]).summary
    cfg = api.resolve(overrides=[*base, "experiment.n_seeds=64", "experiment.chunk_size=32"])
    streamed, _ = api.run_directory(cfg, tmp_path / "streamed")
    assert streamed["recovery"] == whole["recovery"] and streamed["world_truth"] == whole["world_truth"]
    shards = []
    for start in (0, 32):
        cfg = api.resolve(overrides=[*base, "experiment.n_seeds=32", f"experiment.seed_start={start}"])
        api.run_directory(cfg, tmp_path / f"shard{start}")
        shards.append(tmp_path / f"shard{start}")
    _, merged = aggregate.merge_shards(shards)
    assert merged["recovery"] == whole["recovery"] and merged["claims"] == []
