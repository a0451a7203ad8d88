"""Reproduction study of the paper's learning-to-detour claims (paper §5.3-5.4, SPEC §7).

For every configuration below the script runs ``acslwl-run`` (the CLI, as a subprocess, so every
number comes from the same code path as a user's run), reads the claim verdicts that the run itself
wrote (``summary.json["claims"]``, computed by :mod:`acslwl_jax.output.claims`: this script keeps
no verdict logic), adds descriptive measurements from the run's files (``seeds.parquet``,
``steps.parquet``, ``cpts.npz``) and writes

* the tables of ``docs/reproduction.md`` between its ``<!-- BEGIN GENERATED: name -->`` /
  ``<!-- END GENERATED: name -->`` markers (the prose around them is left alone; nothing in a
  table is typed by hand);
* long-format CSVs and PNG figures into ``docs/reproduction/``.

Usage::

    python scripts/reproduction.py                  # the full study, 1,024 seeds per configuration
    python scripts/reproduction.py --seeds 512      # the committed study's size (~10 min on 2 loaded cores)
    python scripts/reproduction.py --tiny --out /tmp/r --doc /tmp/r/doc.md --assets /tmp/r/assets
    python scripts/reproduction.py --only faithful,clip   # a subset (tables of the others kept out)

Runs are kept in ``--out`` (default ``outputs/reproduction``, git-ignored) and a finished run (``DONE``) is not run
again (``acslwl-run``'s resume), so re-generating the tables after editing the prose is cheap.

"Before" is epoch 0 (the paper prior, no hidden variable). "After" is the **final model**: each seed's
final epoch, its convergence epoch under ``experiment.stop`` or the last one
(``acslwl_jax.output.claims.after_epochs``, the epochs the runs' own ``summary.json["claims"]`` are
scored on); the first epoch played with the hidden variable (``detect_epoch + 1``, a transient the
loop goes on to replace) is reported apart, as the ``claims_first`` column and the "first HV epoch"
columns. Rates carry Wilson 95 % intervals; means carry their standard error; before/after
differences are paired over the seeds that have a hidden variable, with the one-sided Wilcoxon
signed-rank p-value (``output.stats.paired_test``).

Running (``acslwl-run`` unless a run's ``DONE`` verifies), loading (``acslwl_jax.load_run``), the
generated blocks and the verdict cells are acslwl_jax/output/report.py's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import sys
import time

import numpy as np
import pandas as pd

import acslwl_jax
from acslwl_jax.output import claims as claims_lib
from acslwl_jax.output import report, stats

ROOT = pathlib.Path(__file__).resolve().parents[1]
OBS = ("D", "HA", "BT", "TVF")
Z95 = 1.959963984540054

# The paper's printed values (§5.3, Tables "Learned CPT of HV" and "Marginalized CPT of BT_{t+1}").
PAPER_HV = {  # P(HV = 1 | BT_t = bt, D_t = d), [bt][d]
    0: [0.185, 0.297, 0.750, 0.500, 0.500],
    1: [0.500, 0.917, 0.889, 0.500, 0.500],
}
PAPER_BT = {  # P(BT_{t+1} = 1 | HV = h, BT_t = bt), (h, bt)
    (0, 0): 0.046,
    (0, 1): 0.327,
    (1, 0): 0.138,
    (1, 1): 0.704,
}
FENCE_X = 4.5  # the barrier's x; an agent centre left of it has not passed the fence yet


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One configuration of the study."""

    name: str
    overrides: tuple[str, ...]
    role: str  # faithful | learned | variant | control
    about: str
    tiny: bool = True  # part of the --tiny study (the test)


CONFIGS = (
    RunSpec("faithful", (), "faithful", "SPEC defaults, the paper's prior DDN (`acslwl-run` defaults)"),
    RunSpec(
        "learned",
        ("agent.initial_ddn=learned",),
        "learned",
        "phase 1 (causal discovery without the fence) learns the initial DDN",
    ),
    RunSpec(
        "learned_union",
        ("agent.initial_ddn=learned", "phase1.parents=union"),
        "learned",
        "phase 1 learns the initial DDN; every CPT also gets the paper's parents (SF, SA, own value)",
        tiny=False,
    ),
    RunSpec("clip", ("+variant=clip",), "variant", "MapBounds clips a move at the wall"),
    RunSpec("pooled", ("+variant=pooled",), "variant", "pooled surprise test over the latent events", tiny=False),
    RunSpec("epoch", ("+variant=epoch",), "variant", "EM on the last epoch's transitions only", tiny=False),
    RunSpec("posterior", ("em.data=posterior",), "variant",
            "EM on the last epoch, the previous fits' counts in the prior", tiny=False),
    RunSpec("update_hv0", ("+variant=update_hv0",), "variant", "EM also re-estimates the HV = 0 slice", tiny=False),
    RunSpec("kappa10", ("em.kappa=10",), "variant", "MAP prior weight 10 instead of 1", tiny=False),
    RunSpec("alpha01", ("surprise.alpha=0.1",), "variant", "test level 0.1 instead of 0.05", tiny=False),
    RunSpec(
        "sidestep",
        ("+variant=sidestep",),
        "variant",
        "the prior's HA transition weighs Step Aside more (agent.p 0.8, not the paper's 0.2)",
        tiny=False,
    ),
)
# Every run carries its own no-fence control (experiment.control=no_fence, claim 0): control.parquet.

FULL_SIZE = ("experiment.n_seeds=1024", "output.trace_seeds=1024")
TINY_SIZE = (
    "experiment.n_seeds=6",
    "output.trace_seeds=6",
    "experiment.t_max=30",
    "experiment.max_epochs=3",
    "em.max_iters=5",
    "phase1.steps=500",
)
COMMON = ("output.progress=false",)


# ----------------------------------------------------------------------------------------------
# Running


def run_overrides(spec: RunSpec, size: tuple[str, ...]) -> list[str]:
    """The ``acslwl-run`` overrides of one configuration (the same list the docs print). A run's own
    overrides come after the size, so that a configuration may shorten the run."""
    return [*size, *spec.overrides]


def command_text(spec: RunSpec, size: tuple[str, ...], out_root: str = "outputs/reproduction") -> str:
    """The shell command that regenerates one configuration's run."""
    return report.command_text(run_overrides(spec, size), f"{out_root}/{spec.name}")


# ----------------------------------------------------------------------------------------------
# A loaded run


@dataclasses.dataclass
class Run:
    """A finished run's tables, the per-step arrays of its traced seeds and its CPTs."""

    name: str
    path: pathlib.Path
    seeds: pd.DataFrame
    steps: pd.DataFrame
    cpts: dict
    summary: dict
    info: dict
    arrays: dict  # name -> array [n_traced, n_epochs, t_max]
    control: pd.DataFrame | None = None  # the no-fence control's rows (control.parquet)

    @property
    def n_seeds(self) -> int:
        return int(self.seeds.seed.nunique())

    @property
    def n_epochs(self) -> int:
        return int(self.seeds.epoch.max()) + 1

    @property
    def t_max(self) -> int:
        return int(self.info["config"]["experiment"]["t_max"])


STEP_ARRAYS = (
    "active",
    "x",
    "y",
    "x_next",
    "y_next",
    "sf",
    "sa",
    "bumped",
    "D",
    "BT",
    "D_next",
    "BT_next",
    "c_u",
    "cs_D",
    "cs_BT",
    "reject_D",
    "reject_BT",
    "latent",
    "reached",
)


def load_run(name: str, path: pathlib.Path) -> Run:
    """A finished run directory through the public loader (``acslwl_jax.load_run``, verified), with its
    traced steps as arrays [n_traced, n_epochs, t_max]."""
    res = acslwl_jax.load_run(path)
    seeds = res.seeds.sort_values(["seed", "epoch"])
    steps = res.steps.sort_values(["seed", "epoch", "t"]).reset_index(drop=True)
    n_tr = int(steps.seed.nunique()) if len(steps) else 0
    n_ep = int(seeds.epoch.max()) + 1
    t_max = int(res.info["config"]["experiment"]["t_max"])
    arrays = {c: steps[c].to_numpy().reshape(n_tr, n_ep, t_max) for c in STEP_ARRAYS} if n_tr else {}
    return Run(name, pathlib.Path(path), seeds, steps, res.cpts, res.summary, res.info, arrays, res.control)


# ----------------------------------------------------------------------------------------------
# Statistics


def rate_of(mask) -> dict:
    """A rate with its Wilson interval (``output.stats.rate``) in this script's format."""
    r = stats.rate(mask)
    return {"value": r["rate"], "lo": r["lo"], "hi": r["hi"], "k": r["k"], "n": r["n"], "kind": "rate"}


def mean_of(values) -> dict:
    """A mean with its normal interval (``output.stats.mean_interval``) in this script's format."""
    return {**stats.mean_interval(values), "kind": "mean"}


def fmt(stat: dict | None, digits: int = 3, pct: bool | None = None) -> str:
    """A rate as ``12.3% [10.1, 14.8]`` (Wilson), a mean as ``1.234 ± 0.012`` (SEM)."""
    if stat is None or not math.isfinite(stat.get("value", math.nan)):
        return "–"
    if stat["kind"] == "rate" if pct is None else pct:
        return f"{100 * stat['value']:.1f}% [{100 * stat['lo']:.1f}, {100 * stat['hi']:.1f}] ({stat['k']}/{stat['n']})"
    v, s = stat["value"], stat["sem"]
    big = abs(v) >= 1e4
    if big:
        return f"{v:.3g} ± {s:.2g}"
    return f"{v:.{digits}f} ± {s:.{digits}f}"


# ----------------------------------------------------------------------------------------------
# Per-seed measurements


def after_epochs(run: Run) -> dict[str, np.ndarray]:
    """Per seed: the epoch of 'before' (0), 'final' (the final model, as the claims score it) and
    'first' (the first epoch with the HV): ``claims.after_epochs``; -1 where the seed has none."""
    out = {"before": np.zeros(run.n_seeds, np.int64)}
    for window in (claims_lib.FINAL, claims_lib.FIRST):
        epoch, has = claims_lib.after_epochs(run.seeds, window)
        out[window] = np.where(has, epoch, -1)
    return out


def _pick(per_epoch: np.ndarray, epochs: np.ndarray) -> np.ndarray:
    """per_epoch[seed, epoch] at epochs[seed]; NaN where epochs is -1."""
    idx = np.clip(epochs, 0, per_epoch.shape[1] - 1)
    out = np.take_along_axis(per_epoch.astype(np.float64), idx[:, None], axis=1)[:, 0]
    return np.where(epochs >= 0, out, np.nan)


def seed_epoch_matrix(run: Run, column: str) -> np.ndarray:
    """A seeds-table column as [n_seeds, n_epochs]."""
    s = run.seeds.sort_values(["seed", "epoch"])
    return s[column].to_numpy().reshape(run.n_seeds, run.n_epochs)


def step_measures(run: Run) -> dict[str, np.ndarray]:
    """Per (traced seed, epoch) quantities computed from the steps: [n_traced, n_epochs]."""
    a = run.arrays
    act = a["active"].astype(bool)
    t = np.arange(run.t_max)[None, None, :]
    right = act & (a["sa"] > 5)
    first_right = np.where(right.any(-1), np.where(right, t, run.t_max).min(-1), np.nan)
    fence = act & (a["x"] < FENCE_X)
    out = {"first_right_t": first_right.astype(np.float64)}
    for name, values in (("cs_BT", a["cs_BT"]), ("cs_D", a["cs_D"]), ("abs_cu", np.abs(a["c_u"]))):
        v = values.astype(np.float64)
        with np.errstate(invalid="ignore"):
            n_f = fence.sum(-1)
            out[f"fence_{name}"] = np.where(n_f > 0, np.where(fence, v, 0).sum(-1) / np.maximum(n_f, 1), np.nan)
    bump = act & a["bumped"].astype(bool)
    n_b = bump.sum(-1)
    for name in ("cs_BT", "cs_D"):
        v = a[name].astype(np.float64)
        out[f"bump_{name}"] = np.where(n_b > 0, np.where(bump, v, 0).sum(-1) / np.maximum(n_b, 1), np.nan)
    return out


# ----------------------------------------------------------------------------------------------
# Claims


def _from_summary(r: dict | None) -> dict | None:
    """A rate of ``summary.json`` (``{rate, lo, hi, k, n}``) in this script's format."""
    return None if r is None else {"value": r["rate"], "lo": r["lo"], "hi": r["hi"], "k": r["k"], "n": r["n"],
                                   "kind": "rate"}


def claim_detection(run: Run) -> dict:
    """Detection in epoch 0 (the run's own summary) and what the first latent event of a traced seed is."""
    out = {"detected_epoch0": _from_summary(run.summary["detection_rate_epoch0"]),
           "hv_added": _from_summary(run.summary["hv_added_rate"])}
    if run.arrays:
        a = run.arrays
        lat = a["latent"][:, 0].astype(bool)
        has = lat.any(-1)
        t0 = np.where(has, lat.argmax(-1), -1)
        bumped_then = np.where(
            has, np.take_along_axis(a["bumped"][:, 0], np.maximum(t0, 0)[:, None], axis=1)[:, 0], False
        )
        bt_on = np.where(
            has, np.take_along_axis(a["BT_next"][:, 0] > a["BT"][:, 0], np.maximum(t0, 0)[:, None], axis=1)[:, 0], False
        )
        out["first_latent_at_step0"] = rate_of(t0[has] == 0) if has.any() else None
        out["first_latent_is_bump"] = rate_of(bumped_then[has]) if has.any() else None
        out["first_latent_bt_switch_on"] = rate_of(bt_on[has]) if has.any() else None
    return out


def claim_related(run: Run) -> dict:
    """The related sets of epoch 0 and the final structures, as the run's summary counts them."""
    related = run.summary["related_sets_epoch0"]
    structures = run.summary["structure_sets"]
    first = run.seeds[run.seeds.epoch == 0]
    rel = {k: _from_summary(v) for k, v in related.items()}
    other = first.related_set.astype(str).isin(["D+BT", "BT"]).to_numpy()
    out = {
        "related_D+BT": rel.get("D+BT") or rate_of(np.zeros(run.n_seeds, bool)),
        "related_BT": rel.get("BT") or rate_of(np.zeros(run.n_seeds, bool)),
        "related_other": rate_of(~other),
        "BT_related": rate_of(first.related_BT),
        "D_related": rate_of(first.related_D),
        "structure_D+BT": _from_summary(structures.get("D+BT")) or rate_of(np.zeros(run.n_seeds, bool)),
    }
    ranked = lambda sets: sorted(sets, key=lambda k: -sets[k]["k"])[:6]  # noqa: E731
    out["sets_epoch0"] = {k: rel[k] for k in ranked(related)}
    out["structure_sets"] = {k: _from_summary(structures[k]) for k in ranked(structures)}
    return out


def _last_em_epoch(run: Run) -> np.ndarray:
    em = seed_epoch_matrix(run, "em_ran").astype(bool)
    e = np.where(em, np.arange(run.n_epochs)[None, :], -1).max(1)
    return e


def claim_hv_table(run: Run) -> dict:
    """Learned P(HV=1 | BT_t, D_t) over the seeds whose structure is exactly {D, BT}."""
    struct = run.cpts["structure"].astype(bool)
    exact = struct[:, 0] & struct[:, 2] & ~struct[:, 1] & ~struct[:, 3]
    hv = run.cpts["hv"][:, :, 0, :, 0]  # [n, d, bt]
    cells = {}
    # The (D, BT) cells in the data of each seed's last fit (cpts.npz hv_visits, all em.data modes).
    visited = run.cpts["hv_visits"].sum(axis=(2, 4)) > 0 if "hv_visits" in run.cpts else None  # [n, d, bt]
    for bt in (0, 1):
        for d in range(5):
            v = hv[exact, d, bt].astype(np.float64)
            cell = {"paper": PAPER_HV[bt][d], "n": int(v.size)}
            if v.size:
                cell.update(
                    mean=float(v.mean()),
                    q05=float(np.quantile(v, 0.05)),
                    q95=float(np.quantile(v, 0.95)),
                    above_half=rate_of(v > 0.5 + 1e-6),
                    exactly_half=rate_of(np.abs(v - 0.5) < 1e-6),
                )
                if visited is not None:
                    vis = (
                        visited[: hv.shape[0]][exact[: visited.shape[0]], d, bt]
                        if visited.shape[0] == hv.shape[0]
                        else None
                    )
                    if vis is not None:
                        cell["visited"] = rate_of(vis)
                        cell["unvisited_is_half"] = rate_of(np.abs(v[~vis] - 0.5) < 1e-6) if (~vis).any() else None
                        cell["visited_above_half"] = rate_of(v[vis] > 0.5 + 1e-6) if vis.any() else None
            cells[(bt, d)] = cell
    return {"n_exact": int(exact.sum()), "cells": cells}


def em_data(run: Run) -> str:
    return run.info["config"]["em"]["data"]


def claim_bt_table(run: Run) -> dict:
    """Action-marginalised P(BT_{t+1}=1 | HV, BT_t): uniform over the 55 actions (SPEC §7) and
    weighted by the seed's own action frequencies at BT_t (all its epochs)."""
    from acslwl_jax.output.tables import marginal_bt_table

    struct = run.cpts["structure"].astype(bool)
    with_bt = struct[:, 2]
    cpt = run.cpts["cpt_BT"].astype(np.float64)  # [n, bt', bt, sf, sa, h]
    uni = marginal_bt_table(cpt)  # [n, h, bt, bt']
    out = {"n_bt": int(with_bt.sum()), "uniform": {}, "weighted": {}}
    weighted = None
    if run.arrays and run.arrays["active"].shape[0] == cpt.shape[0]:
        a = run.arrays
        act = a["active"].astype(bool)
        n = act.shape[0]
        counts = np.zeros((n, 2, 5, 11))
        for b in (0, 1):
            m = act & (a["BT"] == b)
            for i in range(n):
                np.add.at(counts[i, b], (a["sf"][i][m[i]], a["sa"][i][m[i]]), 1.0)
        w = counts / np.maximum(counts.sum((-2, -1), keepdims=True), 1.0)
        w = np.where(counts.sum((-2, -1), keepdims=True) > 0, w, 1.0 / 55)
        # P(bt'=1 | h, bt) = sum_a w[bt, a] T[1, bt, a, h]
        weighted = np.einsum("nbfs,nbfsh->nhb", w, cpt[:, 1])
    for h in (0, 1):
        for b in (0, 1):
            vals = uni[with_bt, h, b, 1]
            out["uniform"][(h, b)] = mean_of(vals)
            if weighted is not None:
                out["weighted"][(h, b)] = mean_of(weighted[with_bt, h, b])
    for b in (0, 1):
        out[f"uniform_more_bt1_bt{b}"] = rate_of(uni[with_bt, 1, b, 1] > uni[with_bt, 0, b, 1] + 1e-6)
        if weighted is not None:
            out[f"weighted_more_bt1_bt{b}"] = rate_of(weighted[with_bt, 1, b] > weighted[with_bt, 0, b] + 1e-6)
    out["before_uniform_bt0_stay0"] = float(uni[:, 0, 0, 0].mean())
    out["before_uniform_bt1_to0"] = float(uni[:, 0, 1, 0].mean())
    return out


def paired(run: Run, before: np.ndarray, after: np.ndarray) -> dict:
    """before / after per seed (NaN where absent) -> means, paired difference, share that dropped.

    A change smaller than 1e-6 (relative) counts as no change (float32 round-off).
    """
    ok = np.isfinite(before) & np.isfinite(after)
    b, a = before[ok], after[ok]
    tol = 1e-6 * np.maximum(1.0, np.abs(b))
    return {
        "before": mean_of(before[np.isfinite(before)]),
        "after": mean_of(a),
        "diff": mean_of(a - b),
        "dropped": rate_of(a < b - tol),
        "rose": rate_of(a > b + tol),
        "wilcoxon": stats.paired_test(b, a),
    }


def claim_before_after(run: Run) -> dict:
    """Surprise (claim 5), behaviour (claim 6) and reaching the target (claim 7)."""
    ep = after_epochs(run)
    out: dict = {}
    seed_cols = {
        "mean_cs_BT": "mean C_S(BT) per step",
        "mean_cs_D": "mean C_S(D) per step",
        "mean_abs_cu": "mean |C_U| per step",
        **{f"{stat}_{v}": stat for stat in ("surprisal", "cs_median", "cs_trimmed", "reject_share", "n_impossible")
           for v in ("BT", "D", "CU")},
        "fence_steps": "steps left of the fence",
        "bumps": "bumps per epoch",
        "right_share": "share of steps with Step Aside right",
        "mean_forward": "mean Step Forward category",
        "steps": "steps per epoch",
    }
    mats = {c: seed_epoch_matrix(run, c).astype(np.float64) for c in seed_cols}
    sm = step_measures(run) if run.arrays else {}
    traced = run.arrays["active"].shape[0] if run.arrays else 0
    for window in (claims_lib.FINAL, claims_lib.FIRST):
        res = {}
        for c, m in mats.items():
            res[c] = paired(run, _pick(m, ep["before"]), _pick(m, ep[window]))
        for c, m in sm.items():
            e_b, e_a = ep["before"][:traced], ep[window][:traced]
            res[c] = paired(run, _pick(m, e_b), _pick(m, e_a))
        reached = seed_epoch_matrix(run, "reached").astype(bool)
        has = ep[window] >= 0
        res["reached_before"] = rate_of(reached[:, 0])
        res["reached_after"] = rate_of(_pick(reached, ep[window])[has] > 0.5) if has.any() else None
        out[window] = res
    return out


def learned_action_share(run: Run) -> dict:
    """Share of the first HV epoch's BT_t = 1 steps whose (BT_t, SF, SA) is in the EM's data.

    A CPT column without data keeps the prior (SPEC §5), so an action the EM never saw at the
    fence is still predicted by the prior after learning.
    """
    a = run.arrays
    ep = after_epochs(run)["first"][: a["active"].shape[0]]
    cumulative = em_data(run) in ("cumulative", "posterior")  # every earlier epoch informs the fit
    shares, changed = [], []
    for i in np.flatnonzero(ep >= 0):
        e = int(ep[i])
        prev = range(e) if cumulative else [e - 1]
        seen = set()
        for q in prev:
            m = a["active"][i, q].astype(bool)
            seen |= set(
                zip(a["BT"][i, q][m].tolist(), a["sf"][i, q][m].tolist(), a["sa"][i, q][m].tolist(), strict=True)
            )
        m = a["active"][i, e].astype(bool) & (a["BT"][i, e] == 1)
        if not m.any():
            continue
        trip = zip(a["BT"][i, e][m].tolist(), a["sf"][i, e][m].tolist(), a["sa"][i, e][m].tolist(), strict=True)
        hits = [t in seen for t in trip]
        shares.append(float(np.mean(hits)))
        changed.append(not all(hits))
    return {"share": mean_of(shares), "seeds_with_unseen": rate_of(changed)}


def per_epoch(run: Run) -> dict:
    """Mean bumps and reach per epoch (the run's ``summary["learning_curve"]``) and the mean CPT change."""
    curve = run.summary["learning_curve"]["epochs"]
    return {
        "bumps": [e["bumps"]["mean"] for e in curve],
        "reached": [e["reached"]["rate"] for e in curve],
        "cpt_change": run.seeds.groupby("epoch").cpt_change.mean().tolist(),
    }


def final_positions(run: Run, epoch: int = 0) -> dict:
    """Where the agents are at the end of an epoch (quantiles of x and y) and how far from the target."""
    a = run.arrays
    act = a["active"][:, epoch].astype(bool)
    last = np.where(act.any(-1), run.t_max - 1 - np.argmax(act[:, ::-1], axis=-1), 0)
    x = np.take_along_axis(a["x_next"][:, epoch], last[:, None], axis=1)[:, 0]
    y = np.take_along_axis(a["y_next"][:, epoch], last[:, None], axis=1)[:, 0]
    target = run.info["config"]["env"]["target"]
    dist = np.hypot(target[0] - x, target[1] - y)
    q = (0.05, 0.5, 0.95)
    # "Stuck": the agent's position did not change in x over the last 20 executed steps.
    tail = slice(max(run.t_max - 20, 0), run.t_max)
    xs = a["x_next"][:, epoch, tail]
    stuck_x = (np.ptp(xs, axis=-1) < 1e-6) & ~a["reached"][:, epoch].any(-1)
    return {
        "x": np.quantile(x, q).tolist(),
        "y": np.quantile(y, q).tolist(),
        "dist": np.quantile(dist, q).tolist(),
        "below_fence": rate_of(y < 1.5),
        "x_frozen_last20": rate_of(stuck_x),
        "at_right_wall": rate_of(x >= 10.0 - 1e-6),
    }


def measure(run: Run) -> dict:
    out = {
        "name": run.name,
        "n_seeds": run.n_seeds,
        "n_epochs": run.n_epochs,
        "traced": int(run.arrays["active"].shape[0]) if run.arrays else 0,
        "wall_s": float(run.info.get("wall_time_s", math.nan)),
        "detection": claim_detection(run),
        "control_detected": rate_of(run.control.detected) if run.control is not None else None,
        "related": claim_related(run),
    }
    if run.cpts["structure"].any():
        out["hv_table"] = claim_hv_table(run)
        out["bt_table"] = claim_bt_table(run)
    out["before_after"] = claim_before_after(run)
    out["per_epoch"] = per_epoch(run)
    if run.arrays and run.cpts["structure"].any():
        out["learned_actions"] = learned_action_share(run)
    if run.arrays:
        out["positions"] = final_positions(run, 0)
        out["positions_last"] = final_positions(run, run.n_epochs - 1)
    return out


# ----------------------------------------------------------------------------------------------
# Facts computed from the model itself (no run needed)


def binary_reach_table() -> pd.DataFrame:
    """The largest C_S a single observation can produce in the prior's cells, vs z_{0.975}.

    For a binary prediction (1 - q, q) the surprise coefficient of the rare outcome is
    sqrt((1 - q) / q) and of the common one sqrt(q / (1 - q)), so no single observation can reach
    z = 1.96 when q > 1 / (1 + 1.96^2) = 0.2066.
    """
    import jax.numpy as jnp

    from acslwl_jax.model import ddn, surprise

    prior = ddn.paper_prior()
    bt = np.asarray(prior.cpts[2])[..., 0]
    d = np.asarray(prior.cpts[0])[..., 0]
    rows = []

    def cs(p, i):
        return float(surprise.surprise_coefficient(jnp.asarray(p, jnp.float32), i))

    for b, sa, label in (
        (0, 5, "BT_t=0, SA=5 (C=0.99)"),
        (0, 6, "BT_t=0, SA!=5 (C=0.95)"),
        (1, 4, "BT_t=1, SA<5 (L=0.5)"),
        (1, 5, "BT_t=1, SA=5 (L=0.6)"),
        (1, 6, "BT_t=1, SA>5 (L=0.65)"),
    ):
        p = bt[:, b, 4, sa]
        rows.append(
            {
                "cell": f"BT_t+1 | {label}",
                "prediction": f"[{p[0]:.2f}, {p[1]:.2f}]",
                "C_S(outcome 0)": cs(p, 0),
                "C_S(outcome 1)": cs(p, 1),
            }
        )
    for sf in (1, 2, 4):
        p = d[:, 2, sf, 5]
        rows.append(
            {
                "cell": f"D_t+1 | D_t=2, SF={sf}",
                "prediction": f"stay {p[2]:.3f}, one bin closer {p[1]:.3f}",
                "C_S(outcome 0)": cs(p, 2),
                "C_S(outcome 1)": cs(p, 1),
            }
        )
    df = pd.DataFrame(rows).rename(
        columns={"C_S(outcome 0)": "C_S(BT'=0 / D stays)", "C_S(outcome 1)": "C_S(BT'=1 / D one bin closer)"}
    )
    df["can reject at alpha=0.05"] = (df.iloc[:, 2:4].max(axis=1) >= Z95).map({True: "yes", False: "no"})
    return df


def prior_side_step_facts() -> dict:
    """Does the paper prior ever choose a Step Aside when BT_t = 0? (why it cannot climb back)."""
    import jax.numpy as jnp

    from acslwl_jax.model import ddn

    prior = ddn.paper_prior()
    straight, gaps = 0, []
    total = 0
    for dd in range(5):
        for ha in range(11):
            for tvf in (0, 1):
                eu = np.asarray(ddn.expected_utility(prior, jnp.array([dd, ha, 0, tvf])))
                total += 1
                best = np.unravel_index(np.argmax(eu), eu.shape)
                straight += int(best[1] == 5)
                side = np.delete(eu, 5, axis=1).max()
                gaps.append(float(eu.max() - side))
    return {"states": total, "straight": straight, "min_gap": min(gaps), "max_gap": max(gaps)}


# ----------------------------------------------------------------------------------------------
# Tables


def _names(results: dict) -> list[str]:
    return [s.name for s in CONFIGS if s.name in results]


def _spec(name: str) -> RunSpec:
    return next(s for s in CONFIGS if s.name == name)


md_table = report.md_table


def table_configs(results: dict, size: tuple[str, ...]) -> pd.DataFrame:
    rows = []
    for name in _names(results):
        s, r = _spec(name), results[name]
        rows.append(
            {
                "configuration": f"`{name}`",
                "what differs from SPEC": s.about,
                "seeds": r["n_seeds"],
                "epochs": r["n_epochs"],
                "wall (s)": f"{r['wall_s']:.0f}",
                "command": f"`{command_text(s, size)}`",
            }
        )
    return pd.DataFrame(rows)


def table_verdicts(results: dict) -> pd.DataFrame:
    """The runs' own verdicts on the final model (``summary.json["claims"]``, :mod:`acslwl_jax.output.claims`),
    each cell followed by the verdict at the first epoch with the HV (``summary.json["claims_first"]``)."""
    return report.verdicts_table({n: results[n] for n in _names(results)})


def table_claim_measures(results: dict) -> pd.DataFrame:
    """What each claim's statistic is, as the claims module states it (first configuration)."""
    first = _names(results)[0]
    return pd.DataFrame([{"claim": c["id"], "statistic of the verdict": c["measure"]}
                         for c in results[first]["claims"]])


def table_convergence(results: dict) -> pd.DataFrame:
    rows = []
    for n in _names(results):
        c = results[n]["convergence"]
        rows.append({"configuration": f"`{n}`",
                     "seeds converged (experiment.stop)": report.rate_text(c["converged_share"]),
                     "median epochs played while learning": f"{c['median_epochs']:g} of {c['max_epochs']}"})
    return pd.DataFrame(rows)


def table_detection(results: dict) -> pd.DataFrame:
    rows = []
    for n in _names(results):
        d, rel = results[n]["detection"], results[n]["related"]
        rows.append(
            {
                "configuration": f"`{n}`",
                "detected in epoch 0": fmt(d["detected_epoch0"]),
                "no-fence control: detected": fmt(results[n].get("control_detected")),
                "HV added": fmt(d["hv_added"]),
                "first latent event at step 0": fmt(d.get("first_latent_at_step0")),
                "… is a BT switch-on (0 → 1)": fmt(d.get("first_latent_bt_switch_on")),
                "… is a bump": fmt(d.get("first_latent_is_bump")),
                "related = D+BT (epoch 0)": fmt(rel["related_D+BT"]),
                "related = BT only": fmt(rel["related_BT"]),
                "other sets": fmt(rel["related_other"]),
                "most common set": max(rel["sets_epoch0"].items(), key=lambda kv: kv[1]["k"])[0],
            }
        )
    return pd.DataFrame(rows)


def table_hv(results: dict, names: list[str]) -> pd.DataFrame:
    rows = []
    for bt in (0, 1):
        for d in range(5):
            row = {"BT_t": bt, "D_t": d, "paper": f"{PAPER_HV[bt][d]:.3f}"}
            for n in names:
                hv = results[n].get("hv_table")
                c = hv["cells"][(bt, d)] if hv else None
                if not c or not c.get("n"):
                    row[f"`{n}`"] = "–"
                    continue
                vis = c.get("visited")
                extra = f"; visited {100 * vis['value']:.0f}%" if vis else ""
                row[f"`{n}`"] = (
                    f"{c['mean']:.3f} [{c['q05']:.3f}, {c['q95']:.3f}]; "
                    f">½ {100 * c['above_half']['value']:.0f}%, "
                    f"=½ {100 * c['exactly_half']['value']:.0f}%{extra}"
                )
            rows.append(row)
    row = {"BT_t": "all", "D_t": "mean abs diff", "paper": "0"}
    for n in names:
        hv = results[n].get("hv_table")
        if hv and hv["n_exact"]:
            diffs = [abs(c["mean"] - c["paper"]) for c in hv["cells"].values()]
            row[f"`{n}`"] = f"{np.mean(diffs):.3f} ({hv['n_exact']} seeds)"
        else:
            row[f"`{n}`"] = "–"
    rows.append(row)
    return pd.DataFrame(rows)


def table_bt(results: dict, names: list[str]) -> pd.DataFrame:
    rows = []
    for h in (0, 1):
        for b in (0, 1):
            row = {"HV": h, "BT_t": b, "paper P(BT'=1)": f"{PAPER_BT[(h, b)]:.3f}"}
            for n in names:
                bt = results[n].get("bt_table")
                if not bt or not bt["n_bt"]:
                    row[f"`{n}` uniform"] = row[f"`{n}` visit-weighted"] = "–"
                    continue
                row[f"`{n}` uniform"] = fmt(bt["uniform"][(h, b)])
                row[f"`{n}` visit-weighted"] = fmt(bt["weighted"].get((h, b)))
            rows.append(row)
    for b in (0, 1):
        row = {"HV": "1 vs 0", "BT_t": b, "paper P(BT'=1)": "more with HV=1"}
        for n in names:
            bt = results[n].get("bt_table")
            if not bt or not bt["n_bt"]:
                row[f"`{n}` uniform"] = row[f"`{n}` visit-weighted"] = "–"
                continue
            row[f"`{n}` uniform"] = "seeds with more: " + fmt(bt[f"uniform_more_bt1_bt{b}"])
            row[f"`{n}` visit-weighted"] = "seeds with more: " + fmt(bt.get(f"weighted_more_bt1_bt{b}"))
        rows.append(row)
    return pd.DataFrame(rows)


BA_ROWS = (
    ("surprisal_BT", "surprisal of BT, mean -log p over possible outcomes (claim 5's statistic)", 5),
    ("surprisal_D", "surprisal of D, mean -log p over possible outcomes (claim 5's statistic)", 5),
    ("surprisal_CU", "surprisal of the utility, mean -log p over possible outcomes (claim 5's statistic)", 5),
    ("cs_median_BT", "C_S(BT), epoch median over possible outcomes (floor-invariant)", 5),
    ("cs_trimmed_BT", "C_S(BT), 10 % trimmed mean over possible outcomes (floor-invariant)", 5),
    ("reject_share_BT", "share of steps where the BT test rejects (floor-invariant)", 5),
    ("n_impossible_BT", "BT outcomes with model probability 0 (floor-invariant)", 5),
    ("cs_median_D", "C_S(D), epoch median over possible outcomes (floor-invariant)", 5),
    ("cs_trimmed_D", "C_S(D), 10 % trimmed mean over possible outcomes (floor-invariant)", 5),
    ("reject_share_D", "share of steps where the D test rejects (floor-invariant)", 5),
    ("n_impossible_D", "D outcomes with model probability 0 (floor-invariant)", 5),
    ("cs_median_CU", "abs C_U, epoch median over possible outcomes (floor-invariant)", 5),
    ("n_impossible_CU", "utility outcomes with model probability 0 (floor-invariant)", 5),
    ("mean_cs_BT", "C_S(BT), epoch mean (floor-dependent)", 5),
    ("mean_cs_D", "C_S(D), epoch mean (floor-dependent)", 5),
    ("mean_abs_cu", "abs C_U, epoch mean (floor-dependent)", 5),
    ("fence_cs_BT", "C_S(BT), mean before passing the fence", 5),
    ("bump_cs_BT", "C_S(BT), mean at bump steps", 5),
    ("bumps", "bumps", 6),
    ("fence_steps", "steps before passing the fence", 6),
    ("first_right_t", "step of the first right Step Aside", 6),
    ("right_share", "share of right Step Aside", 6),
    ("mean_forward", "mean SF category", 6),
    ("steps", "steps in the epoch", 7),
)


def _p(p: float) -> str:
    return "–" if not math.isfinite(p) else f"{p:.2g}"


def table_before_after(r: dict, claims: tuple[int, ...]) -> pd.DataFrame:
    """Epoch 0 against the final model (the claims' *after*), and apart against the first HV epoch."""
    rows = []
    fin, first = r["before_after"][claims_lib.FINAL], r["before_after"][claims_lib.FIRST]
    for key, label, claim in BA_ROWS:
        if claim not in claims or fin.get(key) is None:
            continue
        f, e = fin[key], first[key]
        rows.append(
            {
                "quantity": label,
                "before (epoch 0)": fmt(f["before"]),
                "after (final model)": fmt(f["after"]),
                "paired Δ (final)": fmt(f["diff"]),
                "Wilcoxon p, after < before": _p(f["wilcoxon"]["p_less"]),
                "seeds with a drop (final)": fmt(f["dropped"]),
                "first HV epoch": fmt(e["after"]),
                "paired Δ (first)": fmt(e["diff"]),
            }
        )
    if 7 in claims:
        rows.append(
            {
                "quantity": "target reached",
                "before (epoch 0)": fmt(fin["reached_before"]),
                "after (final model)": fmt(fin["reached_after"]),
                "paired Δ (final)": "",
                "Wilcoxon p, after < before": "",
                "seeds with a drop (final)": "",
                "first HV epoch": fmt(first["reached_after"]),
                "paired Δ (first)": "",
            }
        )
    return pd.DataFrame(rows)


def table_summary_all(results: dict) -> pd.DataFrame:
    """Claims 5-7 across every configuration, the final model vs epoch 0 (claim 5's surprisals)."""
    rows = []
    for n in _names(results):
        ba = results[n]["before_after"][claims_lib.FINAL]
        rows.append(
            {
                "configuration": f"`{n}`",
                "Δ surprisal BT": fmt(ba["surprisal_BT"]["diff"]),
                "Δ surprisal D": fmt(ba["surprisal_D"]["diff"]),
                "Δ surprisal utility": fmt(ba["surprisal_CU"]["diff"]),
                "bumps before → after": f"{ba['bumps']['before']['value']:.2f} → {ba['bumps']['after']['value']:.2f}",
                "Δ first right step": fmt(ba.get("first_right_t", {}).get("diff")),
                "reached before": fmt(ba["reached_before"]),
                "reached after": fmt(ba["reached_after"]),
            }
        )
    return pd.DataFrame(rows)


def table_epochs(results: dict) -> pd.DataFrame:
    rows = []
    for n in _names(results):
        pe, la = results[n]["per_epoch"], results[n].get("learned_actions")
        j = lambda v, f="{:.2f}": " / ".join(f.format(x) for x in v)  # noqa: E731
        rows.append(
            {
                "configuration": f"`{n}`",
                "mean bumps per epoch (0 / 1 / ...)": j(pe["bumps"]),
                "reached per epoch": j(pe["reached"], "{:.3f}"),
                "largest CPT change after the epoch, mean": j(pe["cpt_change"]),
                "first HV epoch: share of BT=1 steps with an action the EM saw": fmt(la["share"]) if la else "–",
                "seeds using an unseen action at BT=1": fmt(la["seeds_with_unseen"]) if la else "–",
            }
        )
    return pd.DataFrame(rows)


def table_positions(results: dict) -> pd.DataFrame:
    rows = []
    for n in _names(results):
        p = results[n].get("positions")
        if not p:
            continue
        q = lambda v: f"{v[1]:.2f} [{v[0]:.2f}, {v[2]:.2f}]"  # noqa: E731
        rows.append(
            {
                "configuration": f"`{n}`",
                "final x (epoch 0)": q(p["x"]),
                "final y": q(p["y"]),
                "distance to target": q(p["dist"]),
                "ends below the fence (y < 1.5)": fmt(p["below_fence"]),
                "x frozen over the last 20 steps": fmt(p["x_frozen_last20"]),
                "at the right wall (x = 10)": fmt(p["at_right_wall"]),
            }
        )
    return pd.DataFrame(rows)


def table_facts(results: dict) -> pd.DataFrame:
    df = binary_reach_table()
    for c in df.columns[2:4]:
        df[c] = df[c].map(lambda v: f"{v:.3f}" if v < 1e3 else f"{v:.3g}")
    return df


def table_bt_before(results: dict) -> pd.DataFrame:
    from acslwl_jax.model import ddn
    from acslwl_jax.output.tables import marginal_bt_table

    prior = np.asarray(ddn.paper_prior().cpts[2])
    m = marginal_bt_table(prior)  # [h, bt, bt']
    bt1 = prior[0, 1, 0, :, 0]  # L over SA
    rows = [
        {
            "quantity": "P(BT'=0 | BT=0), uniform over the 55 actions",
            "paper": "0.954",
            "engine (paper prior)": f"{m[0, 0, 0]:.4f}",
            "possible range over action weightings": f"[{prior[0, 0].min():.2f}, {prior[0, 0].max():.2f}]",
        },
        {
            "quantity": "P(BT'=0 | BT=1), uniform over the 55 actions",
            "paper": "0.673",
            "engine (paper prior)": f"{m[0, 1, 0]:.4f}",
            "possible range over action weightings": f"[{bt1.min():.2f}, {bt1.max():.2f}] (L)",
        },
    ]
    f = results.get("faithful")
    if f and f.get("bt_table"):
        w = f["bt_table"]["weighted"].get((0, 1))
        if w:
            rows.append(
                {
                    "quantity": "P(BT'=0 | BT=1), weighted by the faithful agents' actions",
                    "paper": "0.673",
                    "engine (paper prior)": f"{1 - w['value']:.4f}",
                    "possible range over action weightings": f"[{bt1.min():.2f}, {bt1.max():.2f}]",
                }
            )
    return pd.DataFrame(rows)


def table_side_step() -> pd.DataFrame:
    f = prior_side_step_facts()
    return pd.DataFrame(
        [
            {
                "observation states with BT_t = 0": f["states"],
                "MEU action without Step Aside (SA = 5)": f["straight"],
                "EU margin of SA = 5 over the best side step": f"[{f['min_gap']:.3f}, {f['max_gap']:.3f}]",
            }
        ]
    )


def d_rejection_facts(results: dict) -> pd.DataFrame:
    """Where the D test rejects in epoch 0: at bumps (the paper's mechanism) or elsewhere."""
    rows = []
    cols = ["epoch", "active", "bumped", "x", "D", "D_next", "reject_D", "latent", "cs_D"]
    for n in _names(results):
        steps = pd.read_parquet(results[n]["_path"] / "steps.parquet", columns=cols)
        s = steps[(steps.epoch == 0) & steps.active]
        bump = s[s.bumped]
        rej = s[s.reject_D]
        at_latent = rej[rej.latent]
        rows.append(
            {
                "configuration": f"`{n}`",
                "bump steps with D unchanged": fmt(rate_of(bump.D_next == bump.D)),
                "bump steps where the D test rejects": fmt(rate_of(bump.reject_D)),
                "largest C_S(D) at a bump with D unchanged": f"{bump[bump.D_next == bump.D].cs_D.max():.3f}"
                if len(bump)
                else "–",
                "D rejections with D moving away (prior P = 0)": fmt(rate_of(rej.D_next > rej.D)),
                "D rejections at latent events": f"{len(at_latent)}",
                "… with the agent past the fence (x > 4.5)": fmt(rate_of(at_latent.x > FENCE_X)),
            }
        )
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------------------
# CSV and figures


def long_rows(results: dict) -> pd.DataFrame:
    """Every measured number, long format (configuration, claim, quantity, window, stat)."""
    rows = []

    def add(cfg, claim, quantity, window, stat):
        if stat is None:
            return
        rows.append(
            {
                "configuration": cfg,
                "claim": claim,
                "quantity": quantity,
                "window": window,
                "kind": stat["kind"],
                "value": stat["value"],
                "lo": stat["lo"],
                "hi": stat["hi"],
                "n": stat["n"],
                "sem": stat.get("sem", math.nan),
                "k": stat.get("k", math.nan),
            }
        )

    for n in _names(results):
        r = results[n]
        for k, v in r["detection"].items():
            add(n, 1, k, "epoch0", v)
        for k, v in r["related"].items():
            if k not in ("structure_sets", "sets_epoch0"):
                add(n, 2, k, "epoch0", v)
        if r.get("hv_table"):
            for (bt, d), c in r["hv_table"]["cells"].items():
                for k in ("above_half", "exactly_half", "visited", "unvisited_is_half"):
                    add(n, 3, f"hv_bt{bt}_d{d}_{k}", "final", c.get(k))
        if r.get("bt_table"):
            for kind in ("uniform", "weighted"):
                for (h, b), v in r["bt_table"][kind].items():
                    add(n, 4, f"bt_{kind}_hv{h}_bt{b}_p1", "final", v)
        for window in (claims_lib.FINAL, claims_lib.FIRST):
            for k, v in r["before_after"][window].items():
                if isinstance(v, dict) and "before" in v:
                    for part in ("before", "after", "diff", "dropped"):
                        add(n, 5 if "cs" in k or "cu" in k else 6, f"{k}_{part}", window, v[part])
                elif isinstance(v, dict):
                    add(n, 7, k, window, v)
    return pd.DataFrame(rows)


def hv_rows(results: dict) -> pd.DataFrame:
    rows = []
    for n in _names(results):
        hv = results[n].get("hv_table")
        if not hv:
            continue
        for (bt, d), c in hv["cells"].items():
            rows.append(
                {
                    "configuration": n,
                    "BT_t": bt,
                    "D_t": d,
                    "paper": c["paper"],
                    "n_seeds": c["n"],
                    "mean": c.get("mean"),
                    "q05": c.get("q05"),
                    "q95": c.get("q95"),
                }
            )
    return pd.DataFrame(rows)


def figures(runs: dict[str, Run], assets: pathlib.Path) -> list[pathlib.Path]:
    from acslwl_jax import params
    from acslwl_jax.config import load_config
    from acslwl_jax.output import plots

    written = []
    for name, run in runs.items():
        if _spec(name).role == "control" or not run.arrays:
            continue
        cfg = load_config(run.info["config"])
        ep = after_epochs(run)[claims_lib.FINAL]
        show = list(range(min(6, run.arrays["active"].shape[0])))
        after = int(ep[0]) if ep[0] >= 0 else None
        for label, epoch in (("before", 0), ("after", after)):  # after: seed 0's final model
            if epoch is None:
                continue
            fig = plots.trajectory_figure(run.steps, params.arena(cfg), epoch=epoch, seeds=show)
            fig.axes[0].set_title(f"{name}: epoch {epoch} ({label} learning), seeds {show[0]}-{show[-1]}")
            written.append(plots.save_png(fig, assets / f"{name}_trajectories_{label}.png"))
        written.append(surprise_population_figure(run, assets / f"{name}_surprise_before_after.png"))
    return written


def surprise_population_figure(run: Run, out: pathlib.Path) -> pathlib.Path:
    """Median over seeds of C_S(BT), C_S(D) and abs C_U at each step, before vs the final model."""
    from acslwl_jax.output import plots

    ep = after_epochs(run)[claims_lib.FINAL][: run.arrays["active"].shape[0]]
    fig = plots._figure(7.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    a = run.arrays
    t = np.arange(run.t_max)
    for ax, (key, label) in zip(axes, (("cs_BT", "C_S(BT)"), ("cs_D", "C_S(D)"), ("c_u", "|C_U|")), strict=True):
        for which, colour in (("before", "tab:blue"), ("after", "tab:orange")):
            epochs = np.zeros_like(ep) if which == "before" else ep
            ok = epochs >= 0
            if not ok.any():
                continue
            vals = np.abs(a[key][ok, epochs[ok]].astype(np.float64))
            act = a["active"][ok, epochs[ok]].astype(bool)
            vals = np.where(act, vals, np.nan)
            with np.errstate(all="ignore"):
                med = np.nanmedian(vals, axis=0)
                q75 = np.nanquantile(vals, 0.75, axis=0)
            ax.plot(t, med, color=colour, label=f"{which} (median over seeds)")
            ax.fill_between(t, np.nanquantile(vals, 0.25, axis=0), q75, color=colour, alpha=0.2)
        ax.set_ylabel(label)
        ax.set_yscale("symlog", linthresh=1.0)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("step t")
    fig.suptitle(f"{run.name}: surprise per step, epoch 0 vs the final model")
    return plots.save_png(fig, out)


# ----------------------------------------------------------------------------------------------
# The document


def write_blocks(doc: pathlib.Path, blocks: dict[str, str]) -> None:
    """Replace every generated block of ``doc`` (``report.write_blocks``); missing blocks are appended."""
    report.write_blocks(doc, blocks, title="# Reproduction study (generated tables)\n")


def build_blocks(results: dict, size: tuple[str, ...], tiny: bool) -> dict[str, str]:
    names = _names(results)
    main = [n for n in names if _spec(n).role in ("faithful", "learned")]
    best = [n for n in names if n in RECOMMENDED]
    shown = list(dict.fromkeys(main + best))
    blocks = {
        "meta": (
            f"Generated by `python scripts/reproduction.py{' --tiny' if tiny else ''}` "
            f"from {len(names)} runs of {results[names[0]]['n_seeds']} seeds each "
            f"({', '.join(f'`{n}`' for n in names)}); sizes `{' '.join(size)}`. Verdicts: on the final "
            "model (`summary.json[\"claims\"]`, after = each seed's convergence epoch or its last); "
            "\"first\" = at the first epoch with the HV (`claims_first`, a transient)."
        ),
        "configs": md_table(table_configs(results, size)),
        "verdicts": md_table(table_verdicts(results)),
        "claim-measures": md_table(table_claim_measures(results)),
        "convergence": md_table(table_convergence(results)),
        "detection": md_table(table_detection(results)),
        "hv-table": md_table(table_hv(results, shown)),
        "bt-table": md_table(table_bt(results, shown)),
        "bt-before": md_table(table_bt_before(results)),
        "single-step": md_table(table_facts(results)),
        "d-rejections": md_table(d_rejection_facts(results)),
        "summary-all": md_table(table_summary_all(results)),
        "positions": md_table(table_positions(results)),
        "epochs": md_table(table_epochs(results)),
        "side-step": md_table(table_side_step()),
    }
    for n in shown:
        blocks[f"before-after-{n}"] = md_table(table_before_after(results[n], (5, 6, 7)))
    return blocks


RECOMMENDED = ("clip", "epoch", "sidestep")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="a few seeds and steps (tests)")
    parser.add_argument(
        "--out", default=str(ROOT / "outputs" / "reproduction"), help="directory of the runs (kept between invocations)"
    )
    parser.add_argument("--doc", default=str(ROOT / "docs" / "reproduction.md"))
    parser.add_argument("--assets", default=str(ROOT / "docs" / "reproduction"))
    parser.add_argument("--only", default=None, help="comma-separated configuration names")
    parser.add_argument("--seeds", type=int, default=1024,
                        help="seeds per configuration, all traced (default 1024; the committed study's size is in "
                             "docs/reproduction.md)")
    parser.add_argument("--no-figures", action="store_true")
    args = parser.parse_args(argv)

    size = TINY_SIZE if args.tiny else (FULL_SIZE if args.seeds == 1024 else
                                        (f"experiment.n_seeds={args.seeds}", f"output.trace_seeds={args.seeds}"))
    chosen = [s for s in CONFIGS if (not args.tiny or s.tiny)]
    if args.only:
        wanted = set(args.only.split(","))
        unknown = wanted - {s.name for s in CONFIGS}
        if unknown:
            parser.error(f"unknown configuration(s): {', '.join(sorted(unknown))}")
        chosen = [s for s in chosen if s.name in wanted]
    out_root = pathlib.Path(args.out).resolve()
    out_root.mkdir(parents=True, exist_ok=True)
    assets = pathlib.Path(args.assets)
    assets.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    runs: dict[str, Run] = {}
    results: dict[str, dict] = {}
    for spec in chosen:
        path = out_root / spec.name
        report.ensure_run(path, run_overrides(spec, size), cwd=out_root,
                          log=lambda line, n=spec.name: print(f"[reproduction] {n}: {line}", flush=True))
        run = load_run(spec.name, path)
        runs[spec.name] = run
        results[spec.name] = measure(run)
        results[spec.name]["_path"] = path
        # The verdicts are the run's own (summary.json), never recomputed here.
        results[spec.name]["claims"] = run.summary["claims"]
        results[spec.name]["claims_first"] = run.summary.get("claims_first") or []
        results[spec.name]["convergence"] = run.summary["convergence"]
    blocks = build_blocks(results, size, args.tiny)
    write_blocks(pathlib.Path(args.doc), blocks)
    long_rows(results).to_csv(assets / "claims.csv", index=False)
    hv_rows(results).to_csv(assets / "hv_table.csv", index=False)
    table_verdicts(results).to_csv(assets / "verdicts.csv", index=False)
    if not args.no_figures:
        figures({n: r for n, r in runs.items() if n in ("faithful", "learned", *RECOMMENDED)}, assets)
    print(
        f"[reproduction] {len(results)} configurations, tables -> {args.doc}, "
        f"CSV/PNG -> {assets} ({time.perf_counter() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
