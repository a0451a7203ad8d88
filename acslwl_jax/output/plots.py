"""Figures (matplotlib, Agg canvas): trajectories, surprise traces, learning curves, claims, sweeps.

Every function builds a :class:`matplotlib.figure.Figure` on an explicit Agg canvas (no pyplot, no
global backend switch, so importing this module from a notebook changes nothing) and returns it;
with an output path it is also written as a PNG atomically (temp file + rename). :func:`figure`
gives such an empty figure for a notebook's own drawing.

One run (:func:`run_figures`, what ``acslwl-run output.figures=true`` writes into ``<run>/figures/``):

* :func:`learning_curve_figure` - per epoch the mean bumps and the reach rate with 95 % intervals,
  and the seeds still learning (``summary["learning_curve"]`` when the run has it, else the seeds
  table: :func:`learning_curve`);
* :func:`claims_figure` - the claims' verdict panel: each claim's statistic with its 95 % interval,
  coloured by its verdict;
* :func:`trajectory_figure` - the arena, the fence's spikes, start and target, and the paths of the
  traced seeds in one epoch (bumps marked);
* :func:`surprise_figure` - the paper's figure: the surprise coefficient C_S of every observation
  variable at every step of one seed's epoch, rejected steps red, the others green; IP_HV below.
  A C_S of an outcome the model gave probability 0 is set by ``surprise.p_floor`` / ``v_floor``
  (floor-dependent, SPEC §7): each panel says how many such steps the epoch had;
* :func:`surprise_share_figure`, :func:`utility_surprise_figure` - the paper's normalised surprise
  shares and the utility surprise C_U before and after learning.

A sweep (:func:`sweep_figures`, what the aggregation writes into ``<sweep>/figures/``), from an
:mod:`acslwl_jax.output.aggregate` table:

* :func:`aggregate_figure` - a rate (default: detection in epoch 0) against a swept parameter,
  with Wilson 95 % intervals;
* :func:`related_sets_figure` - the shares of the related-variable sets against a swept parameter;
* :func:`claims_sweep_figure` - every job's claim verdicts (and statistics) across the swept values;
* :func:`learning_curves_figure` - bumps and reach per epoch, one line per configuration.
"""

from __future__ import annotations

import io
import math
import os
import pathlib
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd

from acslwl_jax.output import store, tables

OBS = tables.OBS
REJECT_COLOUR = "tab:red"
ACCEPT_COLOUR = "tab:green"
RATE_LABELS = {"detected": "detection rate", "hv_added": "HV-added rate", "reached": "reach rate"}
VERDICT_COLOURS = {"holds": "tab:green", "fails": "tab:red", "undetermined": "tab:gray"}
FLOOR_NOTE = "floor-dependent"  # the mark of a value set by surprise.p_floor / v_floor (SPEC §7)
Z95 = 1.959963984540054


def figure(width: float = 6.4, height: float = 4.4):
    """An empty :class:`matplotlib.figure.Figure` (constrained layout) on its own Agg canvas: no pyplot,
    no global backend; display it in a notebook with ``IPython.display`` or write it with
    :func:`save_png`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


_figure = figure  # the former private name


def save_png(fig, path: os.PathLike, dpi: int = 110) -> pathlib.Path:
    """Write ``fig`` as a PNG at ``path`` atomically; returns the path."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = pathlib.Path(path)
    store.atomic_write_bytes(path, buf.getvalue())
    return path


class Arena(NamedTuple):
    """The geometry a trajectory figure draws (plain floats; :func:`acslwl_jax.params.arena` builds it
    from ``env.*``). ``Arena()`` is the paper's world (SPEC §1)."""

    width: float = 10.0
    height: float = 15.0
    target: tuple = (10.0, 7.5)
    start: tuple = (1.0, 7.5)
    agent_side: float = 0.75
    barrier: bool = True
    barrier_start: tuple = (4.5, 1.5)
    barrier_end: tuple = (4.5, 15.0)
    spike_gap: float = 0.5
    spike_length: float = 0.5
    reach_radius: float = 0.5


def _seed_path(rows: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    rows = rows.sort_values("t")
    active = rows[rows.active.to_numpy(bool)]
    if len(active) == 0:
        return rows.x.to_numpy()[:1], rows.y.to_numpy()[:1]
    xs = np.append(active.x.to_numpy(), active.x_next.to_numpy()[-1])
    ys = np.append(active.y.to_numpy(), active.y_next.to_numpy()[-1])
    return xs, ys


def trajectory_figure(steps: pd.DataFrame, arena: Arena | None = None, epoch: int = 0,
                      seeds: Sequence[int] | None = None, out: os.PathLike | None = None):
    """The traced seeds' paths in one epoch, over the arena, the fence, the start and the target.

    Args:
      steps: a steps table (``tables.STEP_COLUMNS``): positions ``x, y`` before and
        ``x_next, y_next`` after each step, ``active``, ``bumped``, ``reached``.
      arena: the run's :class:`Arena` (``acslwl_jax.params.arena(config)``; None: the paper's
        world): the arena, the barrier and its spikes, the start, the target and the reach radius.
      epoch: which epoch's steps to draw.
      seeds: the seeds to draw (default: every traced seed in ``steps``).
      out: optional PNG path.

    Returns:
      the matplotlib Figure.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    from acslwl_jax.model import env as env_lib

    env = Arena() if arena is None else arena
    fig = figure(6.4, 7.2)
    ax = fig.add_subplot()
    ax.add_patch(Rectangle((0, 0), env.width, env.height, fill=False, lw=1.2, ec="black"))
    spikes, _ = env_lib.spike_geometry(env.barrier_start, env.barrier_end, env.spike_gap,
                                      env.spike_length)
    fence_style = {"colors": "dimgray", "linewidths": 2.0} if env.barrier else \
        {"colors": "lightgray", "linewidths": 1.0, "linestyles": "dotted"}
    ax.add_collection(LineCollection(spikes.reshape(-1, 2, 2), **fence_style,
                                     label="fence" if env.barrier else "fence (absent)"))
    ax.plot(*zip(env.barrier_start, env.barrier_end, strict=True), color="dimgray", lw=0.6)
    side = env.agent_side
    ax.add_patch(Rectangle((env.start[0] - side / 2, env.start[1] - side / 2), side, side,
                           fill=False, ec="tab:blue", lw=1.0))
    ax.plot(*env.start, "s", color="tab:blue", ms=5, label="start")
    ax.add_patch(Circle(tuple(env.target), env.reach_radius, fill=False, ec="tab:orange", ls="--"))
    ax.plot(*env.target, "*", color="tab:orange", ms=14, label="target")

    rows = steps[steps.epoch == epoch]
    chosen = sorted(rows.seed.unique()) if seeds is None else list(seeds)
    colours = [f"C{i % 10}" for i in range(len(chosen))]
    n_reached = 0
    bump_label = "bump"
    for seed, colour in zip(chosen, colours, strict=True):
        r = rows[rows.seed == seed].sort_values("t")
        if len(r) == 0:
            continue
        xs, ys = _seed_path(r)
        ax.plot(xs, ys, "-", color=colour, lw=1.0, alpha=0.85)
        ax.plot(xs[-1], ys[-1], "o", color=colour, ms=4)
        bumped = r[r.active.to_numpy(bool) & r.bumped.to_numpy(bool)]
        if len(bumped):
            ax.plot(bumped.x_next, bumped.y_next, "x", color=REJECT_COLOUR, ms=4, label=bump_label)
            bump_label = None
        n_reached += bool(r.reached.to_numpy(bool).any())
    ax.set_xlim(-0.3, env.width + 0.3)
    ax.set_ylim(-0.3, env.height + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"epoch {epoch}: {len(chosen)} traced seed(s), {n_reached} reached the target")
    ax.legend(loc="upper left", fontsize=8)
    if out is not None:
        save_png(fig, out)
    return fig


def _scale(ax, values: np.ndarray) -> None:
    v = np.abs(values[np.isfinite(values)])
    if v.size and v.max() > 1e3 * max(np.median(v), 1e-12):
        ax.set_yscale("symlog", linthresh=1.0)


def surprise_figure(steps: pd.DataFrame, seed: int, epoch: int = 0, threshold: float | None = None,
                    out: os.PathLike | None = None, impossible: dict | None = None):
    """C_S of D, HA, BT, TVF at every step of one seed's epoch (the paper's figure), and IP_HV.

    A step whose surprise test rejects the variable (``reject_<v>``) is red, any other green. The
    bottom panel shows the probability of influence of a hidden variable with the latent-event
    threshold and the latent events. The C_S of an outcome the model gave probability 0 is set by the
    floors (``surprise.p_floor``, ``v_floor``): with ``impossible`` each panel states how many of the
    epoch's steps had one, marked floor-dependent (their values, often 1e5 and more, are not
    interpretable; the y axis turns symlog when they dominate).

    Args:
      steps: a steps table (``tables.STEP_COLUMNS``).
      seed: the traced seed to draw.
      epoch: its epoch.
      threshold: the IP_HV threshold of a latent event to draw (None: not drawn).
      out: optional PNG path.
      impossible: ``{variable: count}`` of the epoch's outcomes with model probability 0
        (``n_impossible_<v>`` of the seeds table; :func:`impossible_counts`); None: not stated.

    Returns:
      the matplotlib Figure.
    """
    rows = steps[(steps.seed == seed) & (steps.epoch == epoch)].sort_values("t")
    rows = rows[rows.active.to_numpy(bool)]
    fig = figure(7.5, 9.0)
    axes = fig.subplots(len(OBS) + 1, 1, sharex=True)
    t = rows.t.to_numpy()
    for ax, v in zip(axes, OBS, strict=False):
        cs = rows[f"cs_{v}"].to_numpy(np.float64)
        rej = rows[f"reject_{v}"].to_numpy(bool)
        ax.plot(t, cs, "-", color="lightgray", lw=0.8, zorder=1)
        ax.scatter(t[~rej], cs[~rej], s=14, color=ACCEPT_COLOUR, zorder=2, label="not rejected")
        ax.scatter(t[rej], cs[rej], s=18, color=REJECT_COLOUR, zorder=3, label="rejected")
        _scale(ax, cs)
        ax.set_ylabel(f"C_S({v})")
        note = f"{int(rej.sum())} rejected"
        if impossible is not None and v in impossible:
            k = int(impossible[v])
            note += f"; {k} step(s) at a probability-0 outcome: C_S {FLOOR_NOTE}" if k else \
                "; no probability-0 outcome"
        ax.text(0.99, 0.9, note, transform=ax.transAxes, ha="right", va="top", fontsize=8,
                color="tab:red" if impossible is not None and impossible.get(v) else "black")
    axes[0].legend(loc="upper left", fontsize=8, ncols=2)
    ax = axes[-1]
    ax.plot(t, rows.ip_hv.to_numpy(np.float64), "-", color="tab:purple", lw=1.0)
    latent = rows.latent.to_numpy(bool)
    ax.scatter(t[latent], rows.ip_hv.to_numpy(np.float64)[latent], s=18, color=REJECT_COLOUR,
               zorder=3, label="latent event")
    if threshold is not None:
        ax.axhline(threshold, color="black", ls="--", lw=0.8, label=f"threshold {threshold:g}")
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("IP_HV")
    ax.set_xlabel("step t")
    ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(f"surprise coefficients, seed {seed}, epoch {epoch}")
    if out is not None:
        save_png(fig, out)
    return fig


def impossible_counts(seeds: pd.DataFrame | None, seed: int, epoch: int) -> dict | None:
    """``{variable: n_impossible_<v>}`` of one seed's epoch from a seeds table (None when the table
    lacks the row or the columns): the steps whose C_S is floor-dependent."""
    if seeds is None or len(seeds) == 0 or not {"seed", "epoch"} <= set(seeds.columns):
        return None
    row = seeds[(seeds.seed == seed) & (seeds.epoch == epoch)]
    cols = [f"n_impossible_{v}" for v in OBS]
    if len(row) == 0 or not all(c in row.columns for c in cols):
        return None
    return {v: int(row[f"n_impossible_{v}"].iloc[0]) for v in OBS}


def run_figures(out_dir: os.PathLike, seeds: pd.DataFrame, steps: pd.DataFrame, arena: Arena | None = None,
                threshold: float | None = None, summary: dict | None = None) -> list[pathlib.Path]:
    """The figures of one run, in ``out_dir/figures/`` (``RunResult.save`` with output.figures=true).

    ``learning_curve.png`` (when the seeds table has rows) and ``claims.png`` (when ``summary`` has
    claims); then, for the first and the last traced epoch, ``trajectories_epoch<e>.png`` (every traced
    seed) and ``surprise_seed<s>_epoch<e>.png`` (the first traced seed, floor-dependent C_S counted).
    The trace figures are not drawn when no seed is traced (``output.trace_seeds=0``).

    Args:
      out_dir: the run directory.
      seeds: the run's seeds table.
      steps: the run's steps table.
      arena: the run's :class:`Arena` (None: the paper's world).
      threshold: the IP_HV threshold of a latent event drawn in the surprise figures (None: none).
      summary: the run's ``summary.json`` (None: no claims panel).

    Returns:
      the PNG paths written.
    """
    fig_dir = pathlib.Path(out_dir) / "figures"
    written: list[pathlib.Path] = []
    if seeds is not None and len(seeds) and {"epoch", "bumps", "reached"} <= set(seeds.columns):
        curve = learning_curve(summary, seeds)
        written.append(save_png(learning_curve_figure(curve, title=learning_curve_title(summary, curve)),
                                fig_dir / "learning_curve.png"))
    if summary and summary.get("claims"):
        written.append(save_png(claims_figure(summary["claims"]), fig_dir / "claims.png"))
    if steps is None or len(steps) == 0:
        return written
    epochs = sorted(int(e) for e in steps.epoch.unique())
    first_seed = int(steps.seed.min())
    for e in dict.fromkeys((epochs[0], epochs[-1])):
        written.append(save_png(trajectory_figure(steps, arena, epoch=e),
                                fig_dir / f"trajectories_epoch{e}.png"))
        written.append(save_png(surprise_figure(steps, first_seed, epoch=e, threshold=threshold,
                                                impossible=impossible_counts(seeds, first_seed, e)),
                                fig_dir / f"surprise_seed{first_seed}_epoch{e}.png"))
    return written


# ----------------------------------------------------------------------------------------------
# One run: learning curve, claims, surprise shares, utility surprise

#: The columns of :func:`learning_curve`'s table.
CURVE_COLUMNS = ("epoch", "n", "n_active", "bumps_mean", "bumps_lo", "bumps_hi", "reached_rate", "reached_lo",
                 "reached_hi")


def _curve_from_summary(curve) -> pd.DataFrame | None:
    """``summary["learning_curve"]`` as a :data:`CURVE_COLUMNS` table, or None when it cannot be read
    (absent, or a layout this reader does not know): a list of per-epoch records or a mapping
    ``{epoch: record}``, each with ``bumps`` ``{mean, lo, hi}`` and ``reached`` ``{rate, lo, hi}``."""
    if not curve:
        return None
    if isinstance(curve, dict) and isinstance(curve.get("epochs"), list):
        curve = curve["epochs"]
    items = list(curve.items()) if isinstance(curve, dict) else list(enumerate(curve))
    rows = []
    try:
        for key, rec in items:
            bumps, reached = rec["bumps"], rec["reached"]
            rows.append({"epoch": int(rec.get("epoch", key)), "n": int(rec.get("n", reached.get("n", 0))),
                         "n_active": int(rec.get("n_active", rec.get("learning", (rec.get("still_learning") or {})
                                                                        .get("k", 0))) or 0),
                         "bumps_mean": float(bumps["mean"]), "bumps_lo": float(bumps["lo"]),
                         "bumps_hi": float(bumps["hi"]), "reached_rate": float(reached["rate"]),
                         "reached_lo": float(reached["lo"]), "reached_hi": float(reached["hi"])})
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS)).sort_values("epoch").reset_index(drop=True)


def learning_curve(summary: dict | None = None, seeds: pd.DataFrame | None = None) -> pd.DataFrame:
    """The learning curve of a run: per epoch the mean bumps (95 % normal interval), the reach rate
    (Wilson 95 %), the seeds counted and the seeds still learning (``epoch_active``).

    Read from ``summary["learning_curve"]`` when the run's summary has it, else computed from the
    seeds table.

    Returns:
      a DataFrame with :data:`CURVE_COLUMNS`, one row per epoch.

    Raises:
      ValueError: neither a readable ``summary["learning_curve"]`` nor a seeds table.
    """
    from acslwl_jax.output import stats

    table = _curve_from_summary((summary or {}).get("learning_curve"))
    if table is not None:
        return table
    if seeds is None or len(seeds) == 0:
        raise ValueError("no learning curve: the summary has none and no seeds table was given")
    rows = []
    for e, g in seeds.groupby("epoch", sort=True):
        m = stats.mean_interval(g["bumps"].to_numpy(np.float64))
        r = stats.rate(g["reached"].to_numpy(bool))
        active = int(g["epoch_active"].sum()) if "epoch_active" in g.columns else len(g)
        rows.append({"epoch": int(e), "n": len(g), "n_active": active, "bumps_mean": m["value"],
                     "bumps_lo": m["lo"], "bumps_hi": m["hi"], "reached_rate": r["rate"], "reached_lo": r["lo"],
                     "reached_hi": r["hi"]})
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def learning_curve_title(summary: dict | None, curve: pd.DataFrame) -> str:
    """The learning-curve figure's title: the seeds and, when the summary has it, ``improved_share``
    (the share of seeds whose bumps in each of the last 3 epochs are below their epoch-0 bumps)."""
    n = int(curve.n.max()) if len(curve) else 0
    title = f"learning curve ({n} seeds)"
    imp = ((summary or {}).get("learning_curve") or {})
    imp = imp.get("improved_share") if isinstance(imp, dict) else None
    if imp and imp.get("window"):
        title += (f"\nbumps below epoch 0 in each of epochs {imp['window'][0]}-{imp['window'][-1]}: "
                  f"{100 * imp['rate']:.1f} % of seeds [{100 * imp['lo']:.1f}, {100 * imp['hi']:.1f}]")
    return title


def learning_curve_figure(curve: pd.DataFrame, out: os.PathLike | None = None, title: str | None = None):
    """Bumps per epoch (mean, 95 % interval; the prior's epoch 0 as a dashed reference), the reach rate
    (Wilson 95 %) and the seeds still learning, from :func:`learning_curve`'s table.

    Returns:
      the matplotlib Figure (three panels sharing the epoch axis).
    """
    c = curve.sort_values("epoch")
    e = c.epoch.to_numpy()
    fig = figure(6.4, 6.6)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True, height_ratios=(3, 2, 1.2))
    m = c.bumps_mean.to_numpy(np.float64)
    ax1.errorbar(e, m, yerr=np.clip([m - c.bumps_lo, c.bumps_hi - m], 0, None), fmt="o-", capsize=3, ms=4,
                 color="tab:red")
    if len(m):
        ax1.axhline(m[0], color="gray", ls="--", lw=0.8, label=f"epoch 0 (the prior): {m[0]:.3g}")
        ax1.legend(fontsize=8)
    ax1.set_ylabel("bumps per epoch\n(mean, 95 %)")
    r = c.reached_rate.to_numpy(np.float64)
    ax2.errorbar(e, r, yerr=np.clip([r - c.reached_lo, c.reached_hi - r], 0, None), fmt="o-", capsize=3, ms=4,
                 color="tab:blue")
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_ylabel("target reached\n(Wilson 95 %)")
    ax3.bar(e, c.n_active.to_numpy(), color="tab:gray", width=0.6)
    ax3.set_ylabel("seeds still\nlearning")
    ax3.set_xlabel("epoch")
    ax3.set_xticks(e)
    n = int(c.n.max()) if len(c) else 0
    fig.suptitle(title or f"learning curve ({n} seeds)")
    if out is not None:
        save_png(fig, out)
    return fig


def _claim_records(claims) -> list[dict]:
    return [c.as_dict() if hasattr(c, "as_dict") else dict(c) for c in claims]


def claims_figure(claims, out: os.PathLike | None = None, title: str | None = None):
    """The claims' verdict panel of one run: a row per claim (SPEC §7) with its statistic and 95 %
    interval, the marker coloured by the verdict (holds green, fails red, undetermined grey), the
    verdict, n and the claim's name beside it. Each row has its own scale (shares and differences
    are not comparable).

    Args:
      claims: ``summary["claims"]`` (records) or :class:`acslwl_jax.output.claims.Claim` objects.

    Returns:
      the matplotlib Figure.
    """
    recs = sorted(_claim_records(claims), key=lambda c: c["id"])
    fig = figure(9.0, 0.62 * max(len(recs), 1) + 1.0)
    if not recs:
        fig.text(0.5, 0.5, "no claims", ha="center")
        return fig
    axes = np.atleast_1d(fig.subplots(len(recs), 1))
    for ax, c in zip(axes, recs, strict=True):
        colour = VERDICT_COLOURS.get(c.get("verdict"), "black")
        stat, lo, hi = c.get("statistic"), c.get("lo"), c.get("hi")
        if stat is not None:
            err = None if lo is None or hi is None else [[max(stat - lo, 0)], [max(hi - stat, 0)]]
            ax.errorbar([stat], [0], xerr=err, fmt="o", color=colour, capsize=4, ms=6)
            from acslwl_jax.output.claims import THRESHOLDS

            threshold = THRESHOLDS.get(c.get("id"))  # the claim's own threshold (SPEC §7), dotted
            span = [v for v in (lo, hi, stat, threshold) if v is not None]
            pad = max(max(span) - min(span), abs(stat) * 0.1, 1e-3)
            ax.set_xlim(min(span) - pad, max(span) + pad)
            if threshold is not None:
                ax.axvline(threshold, color="gray", ls=":", lw=0.8)
            from matplotlib.ticker import MaxNLocator

            ax.xaxis.set_major_locator(MaxNLocator(5))
        else:
            ax.set_xlim(0, 1)
            ax.set_xticks([])
            ax.text(0.5, 0, "no statistic", ha="center", va="center", fontsize=8, color=colour)
        ax.set_yticks([])
        ax.tick_params(axis="x", labelsize=7)
        ax.set_ylabel(f"claim {c['id']}", rotation=0, ha="right", va="center", fontsize=9)
        label = f"{c.get('verdict')} (n={c.get('n')}): {c.get('name', '')}"
        ax.text(1.01, 0.5, label, transform=ax.transAxes, va="center", fontsize=8, color=colour)
        for side in ("top", "right", "left"):
            ax.spines[side].set_visible(False)
    after = recs[0].get("after")
    fig.suptitle(title or "the paper's claims, as this run scores them"
                 + (f" (after = {after} model)" if after else "") + ": statistic with 95 % interval",
                 fontsize=10)
    if out is not None:
        save_png(fig, out)
    return fig


def surprise_shares(frame: pd.DataFrame) -> np.ndarray:
    """C_S(X) / sum_Y C_S(Y) per step (rows of a steps table), float[n_steps, 4]; NaN where every C_S
    is 0 (no share defined)."""
    cs = frame[[f"cs_{v}" for v in OBS]].to_numpy(np.float64)
    total = cs.sum(axis=1, keepdims=True)
    return np.where(total > 0, cs / np.where(total > 0, total, 1.0), np.nan)


def surprise_share_figure(steps: pd.DataFrame, seed: int, epoch: int = 0, n_steps: int = 18,
                          out: os.PathLike | None = None):
    """The paper's "normalised surprise coefficients over time": each variable's share of the summed
    C_S per step, for one seed's first ``n_steps`` steps (left) and averaged over every traced seed
    (right). A step at a probability-0 outcome makes its variable's share close to 1 whatever the
    floors, so shares are floor-robust where C_S itself is not."""
    fig = figure(10.0, 3.6)
    ax1, ax2 = fig.subplots(1, 2, sharey=True)
    act = steps[(steps.epoch == epoch) & steps.active.astype(bool)]
    one = act[(act.seed == seed) & (act.t < n_steps)].sort_values("t")
    sh = surprise_shares(one)
    for i, v in enumerate(OBS):
        ax1.plot(one.t, sh[:, i], "o-", ms=3, label=v)
    ax1.set_title(f"seed {seed}, epoch {epoch}, first {n_steps} steps")
    ax1.set_xlabel("step t")
    ax1.set_ylabel("C_S(X) / sum C_S")
    mean = pd.DataFrame(surprise_shares(act), columns=list(OBS)).assign(t=act.t.to_numpy()).groupby("t").mean()
    for v in OBS:
        ax2.plot(mean.index, mean[v], label=v)
    ax2.set_title(f"mean over {act.seed.nunique()} traced seeds, epoch {epoch}")
    ax2.set_xlabel("step t")
    ax2.legend(fontsize=8)
    if out is not None:
        save_png(fig, out)
    return fig


def utility_surprise_figure(steps: pd.DataFrame, seed: int, epochs: Sequence[int | None] = (0,),
                            out: os.PathLike | None = None):
    """The utility surprise C_U per step of one seed (latent events crossed, -z dashed) and the median
    |C_U| over the traced seeds with its interquartile band, for each epoch of ``epochs`` (None
    entries skipped; the first is labelled "before", the others "after")."""
    fig = figure(10.0, 3.8)
    ax1, ax2 = fig.subplots(1, 2)
    for i, epoch in enumerate(e for e in epochs if e is not None):
        colour = f"C{i}"
        label = f"before (epoch {epoch})" if i == 0 else f"after (epoch {epoch})"
        act = steps[(steps.epoch == epoch) & steps.active.astype(bool)]
        one = act[act.seed == seed].sort_values("t")
        ax1.plot(one.t, one.c_u, "o-", ms=3, color=colour, label=label)
        lat = one[one.latent.astype(bool)]
        ax1.plot(lat.t, lat.c_u, "x", color=REJECT_COLOUR, ms=7)
        g = act.assign(abs_cu=act.c_u.abs()).groupby("t").abs_cu
        med = g.median()
        ax2.plot(med.index, med, color=colour, label=label)
        ax2.fill_between(med.index, g.quantile(0.25), g.quantile(0.75), color=colour, alpha=0.2)
    ax1.axhline(-Z95, color="black", ls="--", lw=0.8)
    ax1.set_yscale("symlog", linthresh=1.0)
    ax1.set_title(f"C_U, seed {seed} (x: latent events; dashed: -z)")
    ax1.set_xlabel("step t")
    ax1.legend(fontsize=8)
    ax2.set_yscale("symlog", linthresh=1.0)
    ax2.set_title("|C_U|, median over traced seeds (IQR band)")
    ax2.set_xlabel("step t")
    if out is not None:
        save_png(fig, out)
    return fig


# ----------------------------------------------------------------------------------------------
# A sweep


def _key_text(value) -> str:
    """A group key as text; None and NaN are "null" (a configured null, never dropped)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "null"
    return str(value)


def _rate_lines(ax, sub: pd.DataFrame, x: str, rate: str, by: Sequence[str], categories) -> int:
    """One error-bar line per combination of ``by`` of ``rate_<rate>`` against ``x`` on ``ax``;
    returns the number of combinations (at most 20 drawn)."""
    numeric = categories is None
    # Group keys as text, a null (None/NaN) as "null": under pandas 3 astype(str) keeps NaN missing
    # and groupby would drop those lines (e.g. surprise.detect_threshold=null) without dropna=False.
    groups = list(sub.groupby([sub[c].map(_key_text).rename(c) for c in by], sort=True, dropna=False)) \
        if by else [((), sub)]
    for i, (key, g) in enumerate(groups[:20]):
        g = g.sort_values(x) if numeric else g.assign(_pos=g[x].astype(str).map(
            {c: j for j, c in enumerate(categories)})).sort_values("_pos")
        xs = g[x].to_numpy(np.float64) if numeric else g["_pos"].to_numpy(np.float64)
        r = g[f"rate_{rate}"].to_numpy(np.float64)
        err = np.stack([r - g[f"rate_{rate}_lo"].to_numpy(np.float64),
                        g[f"rate_{rate}_hi"].to_numpy(np.float64) - r])
        key = key if isinstance(key, tuple) else (key,)
        label = ", ".join(f"{c}={k}" for c, k in zip(by, key, strict=True)) or None
        ax.errorbar(xs, r, yerr=np.clip(err, 0, None), fmt="o-", capsize=3, ms=4, lw=1.0,
                    color=f"C{i % 10}", label=label)
    return len(groups)


def _x_axis(ax, sub: pd.DataFrame, x: str, categories) -> None:
    if categories is None:
        vals = sub[x].to_numpy(np.float64)
        if len(vals) and vals.min() > 0 and vals.max() / vals.min() >= 100:
            ax.set_xscale("log")
    else:
        ax.set_xticks(range(len(categories)), categories)
    ax.set_ylim(-0.02, 1.02)


def _sweep_rows(df: pd.DataFrame, x: str, columns: Sequence[str], epoch: int):
    for col in (x, *columns, "epoch"):
        if col not in df.columns:
            raise KeyError(f"aggregate table has no column {col!r}")
    sub = df[df.epoch == epoch]
    if len(sub) == 0:
        raise ValueError(f"aggregate table has no rows for epoch {epoch}")
    n_missing = int(sub[x].isna().sum())
    sub = sub[sub[x].notna()]
    numeric = pd.api.types.is_numeric_dtype(sub[x]) and not pd.api.types.is_bool_dtype(sub[x])
    categories = None if numeric else sorted(sub[x].astype(str).unique())
    return sub, n_missing, categories


def aggregate_figure(df: pd.DataFrame, x: str, out: os.PathLike | None = None, *,
                     rate: str = "detected", epoch: int = 0, by: Sequence[str] | None = None):
    """A rate against a swept parameter, with Wilson 95 % intervals, from an aggregate table.

    Args:
      df: an :func:`acslwl_jax.output.aggregate.aggregate_table` table.
      x: the column on the x axis (e.g. ``"surprise.alpha"``); numeric columns are sorted (log
        axis when they span two decades or more), others are categories. Rows where ``x`` is
        missing (an override ``null``) are left out.
      out: optional PNG path.
      rate: the rate NAME (columns ``rate_NAME``, ``rate_NAME_lo``, ``rate_NAME_hi``).
      epoch: the epoch whose rows are drawn.
      by: columns whose combinations get one line each (default: the other swept override columns).

    Returns:
      the matplotlib Figure.
    """
    sub, n_missing, categories = _sweep_rows(df, x, [f"rate_{rate}", f"rate_{rate}_lo", f"rate_{rate}_hi"],
                                             epoch)
    by = [c for c in tables.swept_columns(df) if c != x] if by is None else list(by)
    fig = figure(6.4, 4.4)
    ax = fig.add_subplot()
    n_groups = _rate_lines(ax, sub, x, rate, by, categories)
    _x_axis(ax, sub, x, categories)
    ax.set_xlabel(x + (f"  ({n_missing} row(s) with {x}=null not shown)" if n_missing else ""))
    label = RATE_LABELS.get(rate, rate.replace("_", " ") + " rate")
    ax.set_ylabel(f"{label}, epoch {epoch} (Wilson 95 %)")
    n = sub.n.iloc[0] if "n" in sub and len(sub) and sub.n.nunique() == 1 else None
    ax.set_title(f"{label} vs {x}" + (f" ({int(n)} seeds per job)" if n else ""))
    if n_groups > 1:
        ax.legend(fontsize=7, loc="best")
        if n_groups > 20:
            ax.text(0.01, 0.01, f"first 20 of {n_groups} lines", transform=ax.transAxes,
                    fontsize=7)
    if out is not None:
        save_png(fig, out)
    return fig


def related_set_names(df: pd.DataFrame, epoch: int = 0, top: int = 3) -> list[str]:
    """The related-variable sets of an aggregate table (``rate_related_<SET>`` columns) ordered by
    their largest share in ``epoch``, the ``top`` most common first (``none`` included)."""
    sets = [c[len("rate_related_"):] for c in df.columns
            if c.startswith("rate_related_") and not c.endswith(("_lo", "_hi"))]
    sub = df[df.epoch == epoch]
    return sorted(sets, key=lambda s: -float(sub[f"rate_related_{s}"].max()) if len(sub) else 0.0)[:top]


def related_sets_figure(df: pd.DataFrame, x: str, out: os.PathLike | None = None, *, epoch: int = 0,
                        sets: Sequence[str] | None = None, by: Sequence[str] | None = None):
    """The share of seeds whose related-variable set in ``epoch`` is exactly SET (Wilson 95 %), one
    panel per SET (default: the three most common, :func:`related_set_names`), against a swept column,
    one line per combination of the other swept columns. The paper's answer is ``D+BT``.

    Returns:
      the matplotlib Figure.
    """
    sets = related_set_names(df, epoch) if sets is None else list(sets)
    if not sets:
        raise KeyError("aggregate table has no rate_related_<SET> column")
    cols = [f"rate_related_{s}{suf}" for s in sets for suf in ("", "_lo", "_hi")]
    sub, n_missing, categories = _sweep_rows(df, x, cols, epoch)
    by = [c for c in tables.swept_columns(df) if c != x] if by is None else list(by)
    fig = figure(3.4 * len(sets) + 0.6, 4.0)
    axes = np.atleast_1d(fig.subplots(1, len(sets), sharey=True))
    n_groups = 0
    for ax, name in zip(axes, sets, strict=True):
        n_groups = _rate_lines(ax, sub, x, f"related_{name}", by, categories)
        _x_axis(ax, sub, x, categories)
        ax.set_title(f"related set = {name}")
        ax.set_xlabel(x + (f" ({n_missing} null rows not shown)" if n_missing else ""))
    axes[0].set_ylabel(f"share of seeds, epoch {epoch} (Wilson 95 %)")
    if n_groups > 1:
        axes[-1].legend(fontsize=7, loc="best")
    if out is not None:
        save_png(fig, out)
    return fig


def _job_labels(df: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """One row per job (its first epoch's), ordered by the swept columns, and each job's label (the
    swept values, or the job directory when nothing is swept)."""
    swept = tables.swept_columns(df)
    jobs = df.sort_values("epoch").drop_duplicates("job")
    if swept:
        jobs = jobs.assign(**{f"_k{i}": jobs[c].map(_key_text) for i, c in enumerate(swept)})
        jobs = jobs.sort_values([f"_k{i}" for i in range(len(swept))], kind="stable")
        labels = ["\n".join(f"{c.split('.')[-1]}={_key_text(r[c])}" for c in swept) for _, r in jobs.iterrows()]
    else:
        labels = [str(j) for j in jobs.job]
    return jobs, labels


def claims_sweep_figure(df: pd.DataFrame, out: os.PathLike | None = None):
    """Every job's claim verdicts across the swept values: a grid of claims (rows) by jobs (columns),
    each cell coloured by the verdict (holds green, fails red, undetermined grey, missing white) and
    showing the claim's statistic, from the aggregate table's ``claim<id>_verdict`` / ``_stat``.

    Returns:
      the matplotlib Figure.
    """
    from matplotlib.colors import to_rgba

    ids = sorted(int(c[len("claim"):-len("_verdict")]) for c in df.columns
                 if c.startswith("claim") and c.endswith("_verdict") and c[len("claim"):-len("_verdict")].isdigit())
    if not ids:
        raise KeyError("aggregate table has no claim<id>_verdict column")
    jobs, labels = _job_labels(df)
    grid = np.ones((len(ids), len(jobs), 4))
    fig = figure(max(4.0, 0.9 * len(jobs) + 2.0), 0.45 * len(ids) + 1.8)
    ax = fig.add_subplot()
    for i, cid in enumerate(ids):
        for j, (_, row) in enumerate(jobs.iterrows()):
            verdict = row[f"claim{cid}_verdict"]
            grid[i, j] = to_rgba(VERDICT_COLOURS.get(verdict, "white"), alpha=0.55 if verdict else 1.0)
            stat = row.get(f"claim{cid}_stat")
            text = "-" if stat is None or not np.isfinite(stat) else f"{stat:.3g}"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
    ax.imshow(grid, aspect="auto", interpolation="nearest")
    ax.set_yticks(range(len(ids)), [f"claim {c}" for c in ids], fontsize=8)
    ax.set_xticks(range(len(jobs)), labels, fontsize=7, rotation=90 if len(jobs) > 6 else 0)
    ax.set_title("claim verdicts per job (green holds, red fails, grey undetermined; cell: statistic)",
                 fontsize=9)
    if out is not None:
        save_png(fig, out)
    return fig


def learning_curves_figure(df: pd.DataFrame, out: os.PathLike | None = None, max_lines: int = 20):
    """Bumps per epoch (mean, 95 % normal interval from ``bumps_sem``) and the reach rate per epoch
    (Wilson 95 %), one line per configuration (job) of an aggregate table.

    Returns:
      the matplotlib Figure.
    """
    for col in ("job", "epoch", "bumps_mean", "bumps_sem", "rate_reached", "rate_reached_lo", "rate_reached_hi"):
        if col not in df.columns:
            raise KeyError(f"aggregate table has no column {col!r}")
    jobs, labels = _job_labels(df)
    fig = figure(9.0, 4.2)
    ax1, ax2 = fig.subplots(1, 2, sharex=True)
    for i, (job, label) in enumerate(list(zip(jobs.job, labels, strict=True))[:max_lines]):
        g = df[df.job == job].sort_values("epoch")
        e = g.epoch.to_numpy()
        label = label.replace("\n", ", ")
        ax1.errorbar(e, g.bumps_mean, yerr=Z95 * g.bumps_sem.to_numpy(np.float64), fmt="o-", ms=3, capsize=2,
                     lw=1.0, color=f"C{i % 10}", label=label)
        r = g.rate_reached.to_numpy(np.float64)
        ax2.errorbar(e, r, yerr=np.clip([r - g.rate_reached_lo, g.rate_reached_hi - r], 0, None), fmt="o-", ms=3,
                     capsize=2, lw=1.0, color=f"C{i % 10}", label=label)
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("bumps per epoch (mean, 95 %)")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("target reached (Wilson 95 %)")
    ax2.set_ylim(-0.02, 1.02)
    if len(jobs) > 1:
        ax1.legend(fontsize=6, loc="best")
    title = "learning curves per configuration"
    if len(jobs) > max_lines:
        title += f" (first {max_lines} of {len(jobs)})"
    fig.suptitle(title)
    if out is not None:
        save_png(fig, out)
    return fig


def sweep_figures(df: pd.DataFrame, fig_dir: os.PathLike) -> list[pathlib.Path]:
    """The figures of a sweep's aggregate table, in ``fig_dir``: for every swept numeric column
    ``detection_rate_vs_<col>.png``, for every swept column ``related_sets_vs_<col>.png``, and
    ``claims.png`` (when the table has claim columns) and ``learning_curves.png``.

    Returns:
      the PNG paths written.
    """
    fig_dir = pathlib.Path(fig_dir)
    written: list[pathlib.Path] = []
    swept = tables.swept_columns(df)
    has_related = any(c.startswith("rate_related_") for c in df.columns)
    for col in swept:
        numeric = pd.api.types.is_numeric_dtype(df[col]) and not pd.api.types.is_bool_dtype(df[col])
        if not df[col].notna().any():
            continue
        if numeric:
            written.append(save_png(aggregate_figure(df, col), fig_dir / f"detection_rate_vs_{col}.png"))
        if has_related:
            written.append(save_png(related_sets_figure(df, col), fig_dir / f"related_sets_vs_{col}.png"))
    if any(c.startswith("claim") and c.endswith("_verdict") for c in df.columns) and \
            df.filter(regex=r"^claim\d+_verdict$").notna().any().any():
        written.append(save_png(claims_sweep_figure(df), fig_dir / "claims.png"))
    if len(df):
        written.append(save_png(learning_curves_figure(df), fig_dir / "learning_curves.png"))
    return written
