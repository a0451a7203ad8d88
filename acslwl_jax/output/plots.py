"""Figures (matplotlib, Agg canvas): trajectories, surprise traces, rates across a sweep.

Every function builds a :class:`matplotlib.figure.Figure` on an explicit Agg canvas (no pyplot, no
global backend switch, so importing this module from a notebook changes nothing) and returns it;
with an output path it is also written as a PNG atomically (temp file + rename).

* :func:`run_figures` - what ``acslwl-run output.figures=true`` writes into ``<run>/figures/``;
* :func:`trajectory_figure` - the arena, the fence's spikes, start and target, and the paths of the
  traced seeds in one epoch (bumps marked);
* :func:`surprise_figure` - the paper's figure: the surprise coefficient C_S of every observation
  variable at every step of one seed's epoch, rejected steps red, the others green; IP_HV below;
* :func:`aggregate_figure` - a rate (default: detection in epoch 0) against a swept parameter,
  with Wilson 95 % intervals, from an :mod:`acslwl_jax.output.aggregate` table.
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


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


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
    fig = _figure(6.4, 7.2)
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
                    out: os.PathLike | None = None):
    """C_S of D, HA, BT, TVF at every step of one seed's epoch (the paper's figure), and IP_HV.

    A step whose surprise test rejects the variable (``reject_<v>``) is red, any other green. The
    bottom panel shows the probability of influence of a hidden variable with the latent-event
    threshold and the latent events.

    Args:
      steps: a steps table (``tables.STEP_COLUMNS``).
      seed: the traced seed to draw.
      epoch: its epoch.
      threshold: the IP_HV threshold of a latent event to draw (None: not drawn).
      out: optional PNG path.

    Returns:
      the matplotlib Figure.
    """
    rows = steps[(steps.seed == seed) & (steps.epoch == epoch)].sort_values("t")
    rows = rows[rows.active.to_numpy(bool)]
    fig = _figure(7.5, 9.0)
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
        ax.text(0.99, 0.9, f"{int(rej.sum())} rejected", transform=ax.transAxes, ha="right",
                va="top", fontsize=8)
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


def run_figures(out_dir: os.PathLike, seeds: pd.DataFrame, steps: pd.DataFrame, arena: Arena | None = None,
                threshold: float | None = None) -> list[pathlib.Path]:
    """The figures of one run, in ``out_dir/figures/`` (``RunResult.save`` with output.figures=true).

    For the first and the last traced epoch: ``trajectories_epoch<e>.png`` (every traced seed) and
    ``surprise_seed<s>_epoch<e>.png`` (the first traced seed). Nothing is drawn when no seed is
    traced (``output.trace_seeds=0``).

    Args:
      out_dir: the run directory.
      seeds: the run's seeds table (unused by the current figures; kept for the job's call).
      steps: the run's steps table.
      arena: the run's :class:`Arena` (None: the paper's world).
      threshold: the IP_HV threshold of a latent event drawn in the surprise figures (None: none).

    Returns:
      the PNG paths written.
    """
    del seeds
    fig_dir = pathlib.Path(out_dir) / "figures"
    written: list[pathlib.Path] = []
    if steps is None or len(steps) == 0:
        return written
    epochs = sorted(int(e) for e in steps.epoch.unique())
    first_seed = int(steps.seed.min())
    for e in dict.fromkeys((epochs[0], epochs[-1])):
        written.append(save_png(trajectory_figure(steps, arena, epoch=e),
                                fig_dir / f"trajectories_epoch{e}.png"))
        written.append(save_png(surprise_figure(steps, first_seed, epoch=e, threshold=threshold),
                                fig_dir / f"surprise_seed{first_seed}_epoch{e}.png"))
    return written


def _key_text(value) -> str:
    """A group key as text; None and NaN are "null" (a configured null, never dropped)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "null"
    return str(value)


def aggregate_figure(df: pd.DataFrame, x: str, out: os.PathLike | None = None, *,
                     rate: str = "detected", epoch: int = 0, by: Sequence[str] | None = None):
    """A rate against a swept parameter, with Wilson 95 % intervals, from an aggregate table.

    Args:
      df: an :func:`acslwl_jax.output.aggregate.aggregate_directory` table.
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
    for col in (x, f"rate_{rate}", f"rate_{rate}_lo", f"rate_{rate}_hi", "epoch"):
        if col not in df.columns:
            raise KeyError(f"aggregate table has no column {col!r}")
    sub = df[df.epoch == epoch]
    if len(sub) == 0:
        raise ValueError(f"aggregate table has no rows for epoch {epoch}")
    n_missing = int(sub[x].isna().sum())
    sub = sub[sub[x].notna()]
    by = [c for c in tables.swept_columns(df) if c != x] if by is None else list(by)
    numeric = pd.api.types.is_numeric_dtype(sub[x]) and not pd.api.types.is_bool_dtype(sub[x])
    categories = sorted(sub[x].astype(str).unique()) if not numeric else None

    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot()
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
    if numeric:
        vals = sub[x].to_numpy(np.float64)
        if len(vals) and vals.min() > 0 and vals.max() / vals.min() >= 100:
            ax.set_xscale("log")
    else:
        ax.set_xticks(range(len(categories)), categories)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(x + (f"  ({n_missing} row(s) with {x}=null not shown)" if n_missing else ""))
    label = RATE_LABELS.get(rate, rate.replace("_", " ") + " rate")
    ax.set_ylabel(f"{label}, epoch {epoch} (Wilson 95 %)")
    n = sub.n.iloc[0] if "n" in sub and len(sub) and sub.n.nunique() == 1 else None
    ax.set_title(f"{label} vs {x}" + (f" ({int(n)} seeds per job)" if n else ""))
    if len(groups) > 1:
        ax.legend(fontsize=7, loc="best")
        if len(groups) > 20:
            ax.text(0.01, 0.01, f"first 20 of {len(groups)} lines", transform=ax.transAxes,
                    fontsize=7)
    if out is not None:
        save_png(fig, out)
    return fig
