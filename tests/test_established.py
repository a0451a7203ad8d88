"""Established latent-variable discovery beside ACSLWL (acslwl_jax.compare_discovery, the [compare] extra):
FCI marks a known latent confounder and no confounder where there is none, on hand-made data; the
comparison on a tiny run gives one row per traced seed; missing traces and a missing package are one
clear error."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("causallearn")

import acslwl_jax as ax  # noqa: E402
from acslwl_jax.output import established  # noqa: E402


def _noisy(rng, clean, levels, p=0.1):
    """``clean`` with each value replaced by a uniform draw with probability p."""
    return np.where(rng.random(clean.size) < p, rng.integers(0, levels, clean.size), clean)


def _chain(rng, n):
    """An observed chain C -> E -> F (three categories), unrelated to the rest."""
    c = rng.integers(0, 3, n)
    e = _noisy(rng, c, 3, 0.2)
    return c, e, _noisy(rng, e, 3, 0.2)


def test_fci_marks_a_latent_confounder():
    """L -> X, L -> Y (L hidden), A -> X, B -> Y: FCI's PAG has X <-> Y; the chain is not bidirected."""
    rng = np.random.default_rng(0)
    n = 1500
    lat, a, b = rng.integers(0, 2, n), rng.integers(0, 2, n), rng.integers(0, 2, n)
    x, y = _noisy(rng, lat | a, 2), _noisy(rng, lat | b, 2)
    c, e, f = _chain(rng, n)
    graph, kept = established.fci_pag(np.column_stack([a, b, x, y, c, e, f]), list("ABXYCEF"), 0.01, "chisq",
                                    tiers=False)
    assert kept == list("ABXYCEF")
    assert established.latent_marks(graph, "X", "Y") == (True, True, "X <-> Y")
    assert established.latent_marks(graph, "Y", "X")[:2] == (True, True)
    assert not established.latent_marks(graph, "C", "E")[0] and established.latent_marks(graph, "C", "F")[2] == "none"
    assert established.edge_text(graph, "A", "X") == "A o-> X"
    assert established.bidirected(graph) == ["X <-> Y"]


def test_fci_marks_no_confounder_without_one():
    """A -> X <- A2, X -> Y <- B (everything observed): the X - Y edge is X --> Y (FCI's rule R1 after the
    collider at X), neither latent nor possible; the same without the collider at X is X o-> Y (a
    latent cause is possible there: Markov-equivalent)."""
    rng = np.random.default_rng(1)
    n = 1500
    a, a2, b = rng.integers(0, 2, n), rng.integers(0, 2, n), rng.integers(0, 2, n)
    x = _noisy(rng, a | a2, 2)
    y = _noisy(rng, x | b, 2)
    c, e, f = _chain(rng, n)
    graph, _ = established.fci_pag(np.column_stack([a, a2, b, x, y, c, e, f]), ["A", "A2", "B", *"XYCEF"], 0.01,
                                   "chisq", tiers=False)
    assert established.latent_marks(graph, "X", "Y") == (False, False, "X --> Y")
    graph, _ = established.fci_pag(np.column_stack([a, b, x, y]), list("ABXY"), 0.01, "chisq", tiers=False)
    assert established.latent_marks(graph, "X", "Y") == (False, True, "X o-> Y")


def _fake_steps(latent: bool, n: int = 1500, seed: int = 0) -> pd.DataFrame:
    """A one-seed steps table whose BT' and D' share a hidden cause (``latent``) or not: BT' from BT and
    the hidden bit, D' from SF and the hidden bit; the other columns random."""
    rng = np.random.default_rng(seed)
    hidden = rng.integers(0, 2, n) if latent else np.zeros(n, np.int64)
    cols = {"D": rng.integers(0, 3, n), "HA": rng.integers(0, 3, n), "BT": rng.integers(0, 2, n),
            "TVF": rng.integers(0, 2, n), "sf": rng.integers(0, 2, n), "sa": rng.integers(0, 3, n),
            "HA_next": rng.integers(0, 3, n), "TVF_next": rng.integers(0, 2, n)}
    cols["BT_next"] = _noisy(rng, cols["BT"] | hidden, 2)
    cols["D_next"] = _noisy(rng, cols["sf"] | hidden, 2)
    df = pd.DataFrame(cols)
    df["seed"], df["epoch"], df["t"], df["active"] = 3, np.arange(n) // 100, np.arange(n) % 100, True
    return df


def _fake_seeds(detected: bool) -> pd.DataFrame:
    return pd.DataFrame({"seed": [3, 3], "epoch": [0, 1], "detected": [detected, False],
                         "detect_epoch": [0 if detected else -1] * 2,
                         "structure_set": ["D+BT" if detected else "none"] * 2})


@pytest.mark.parametrize("latent", [True, False])
def test_discovery_table_reads_the_transitions_and_marks_BT_D(latent):
    """The whole per-seed path (steps columns -> x_t, a_t, x_{t+1} nodes -> FCI with the temporal tiers
    -> the BT' - D' rule): a hidden common cause of BT' and D' is marked BT' <-> D', and without it
    BT' and D' are not adjacent. Inactive (padding) rows are left out of the data."""
    steps = _fake_steps(latent)
    padding = steps.iloc[:50].assign(active=False, BT_next=1, D_next=1)
    table = established.discovery_table(pd.concat([steps, padding]), _fake_seeds(latent), alpha=0.01)
    row = table.iloc[0]
    assert len(table) == 1 and row.seed == 3 and row.n_samples == len(steps)
    assert bool(row.fci_latent_BT_D) is latent and bool(row.fci_possible_latent_BT_D) is latent
    assert row.fci_edge_BT_D == ("BT' <-> D'" if latent else "none")
    assert row.fci_bidirected == ("D' <-> BT'" if latent else "") and bool(row.fci_any_latent) is latent
    assert established.bidirected_counts(table) == ("`D' <-> BT'` 1" if latent else "none")
    assert bool(row.acslwl_detected) is latent and bool(row.acslwl_BT_D) is latent
    s = established.summary(table).set_index("metric")
    assert s.loc["fci_latent_BT_D", "k"] == int(latent) and s.loc["fci_latent_BT_D", "n"] == 1


def test_transitions_shape_and_order():
    steps = _fake_steps(False, n=300).sample(frac=1.0, random_state=0)
    data = established.transitions(steps, 3)
    assert data.shape == (300, len(established.NODES))
    ordered = steps.sort_values(["epoch", "t"])
    np.testing.assert_array_equal(data[:, established.NODES.index("D'")], ordered["D_next"].to_numpy())
    np.testing.assert_array_equal(data[:, established.NODES.index("SF")], ordered["sf"].to_numpy())


@pytest.fixture(scope="module")
def tiny_run():
    return ax.run(overrides=["+sweep=tiny", "experiment.n_seeds=8", "output.trace_seeds=8", "experiment.t_max=20"])


def test_compare_discovery_on_a_run(tiny_run, tmp_path):
    """One row per traced seed with finite runtimes; ACSLWL's columns are the seeds table's; a run
    directory gives the same verdicts as the RunResult."""
    res = ax.compare_discovery(tiny_run, "fci")
    t = res.per_seed
    assert list(t.seed) == list(range(8))
    assert np.isfinite(t.runtime_s).all() and (t.runtime_s >= 0).all()
    counts = tiny_run.steps[tiny_run.steps.active].groupby("seed").size()
    assert list(t.n_samples) == list(counts.to_numpy())
    detected = tiny_run.seeds.groupby("seed").detected.any()
    assert list(t.acslwl_detected) == list(detected.to_numpy())
    structure = tiny_run.seeds.groupby("seed").structure_set.first() == "D+BT"
    assert list(t.acslwl_BT_D) == list(structure.to_numpy())
    s = res.summary.set_index("metric")
    assert s.loc["fci_latent_BT_D", "n"] == 8 and s.loc["acslwl_detected", "k"] == int(detected.sum())
    assert "fci_latent_BT_D" in str(res)
    tiny_run.save(tmp_path / "run")
    again = ax.compare_discovery(tmp_path / "run", "fci", seeds=[1, 2])
    assert list(again.per_seed.seed) == [1, 2]
    pd.testing.assert_frame_equal(again.per_seed.drop(columns="runtime_s"),
                                  t[t.seed.isin([1, 2])].drop(columns="runtime_s").reset_index(drop=True))


def test_compare_discovery_needs_the_trace(tiny_run):
    with pytest.raises(ValueError, match=r"output\.trace_seeds: seeds 9 have no trace"):
        ax.compare_discovery(tiny_run, "fci", seeds=[0, 9])
    bare = dataclasses.replace(tiny_run, steps=tiny_run.steps.iloc[:0])
    with pytest.raises(ValueError, match=r"output\.trace_seeds: no seed is traced"):
        ax.compare_discovery(bare, "fci")
    with pytest.raises(ValueError, match="method must be one of fci, lpcmci"):
        ax.compare_discovery(tiny_run, "pc")
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\)"):
        ax.compare_discovery(tiny_run, "fci", alpha=1.5)


@pytest.mark.parametrize(("method", "module"), [("fci", "causallearn.search.ConstraintBased.FCI"),
                                                ("lpcmci", "tigramite.lpcmci")])
def test_compare_discovery_without_the_extra(tiny_run, monkeypatch, method, module):
    """A missing package is one line naming the [compare] extra (an import of a None module fails)."""
    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(ValueError, match=r"needs .* not installed: .*acslwl-jax\[compare\]"):
        ax.compare_discovery(tiny_run, method)


def test_lpcmci_on_a_run(tiny_run):
    pytest.importorskip("tigramite")
    res = ax.compare_discovery(tiny_run, "lpcmci", seeds=[0, 1])
    t = res.per_seed
    assert list(t.seed) == [0, 1] and np.isfinite(t.runtime_s).all()
    assert t.lpcmci_latent_BT_D.dtype == bool and (t.lpcmci_latent_BT_D <= t.lpcmci_possible_latent_BT_D).all()
