"""Results: batch pytrees -> tidy pandas tables; detection rates with Wilson intervals; atomic I/O.

Tables (DESIGN "Results are tidy tables"):

* ``seeds.parquet``: one row per (seed, epoch), columns :data:`SEED_COLUMNS`;
* ``steps.parquet``: one row per (seed, epoch, step) of the first ``output.trace_seeds`` seeds,
  columns :data:`STEP_COLUMNS`;
* ``control.parquet``: the no-fence control (``experiment.control=no_fence``): one row per seed,
  ``epoch = 0``, the same columns (the seed played epoch 0 with ``env.barrier=false``);
* ``summary.json``: the cross-seed summary (:func:`summarise_run`) with ``claims`` (the final
  model), ``claims_first`` (the first epoch with the HV), ``convergence`` and ``learning_curve``
  (:mod:`acslwl_jax.output.claims`); model-world runs: ``recovery`` instead of the claims
  (:mod:`acslwl_jax.output.recovery`);
* ``cpts.npz``: every seed's final HV CPT, children CPTs, structure masks and ``hv_visits``.

Floor-invariant surprise columns (SPEC §7), for X in D, HA, BT, TVF and CU (= |C_U|), over the
epoch's executed steps: ``reject_share_X`` (share whose test rejects; CU: ``|C_U| >= z``),
``n_impossible_X`` (outcomes the model gave probability 0 before any floor), ``cs_median_X`` and
``cs_trimmed_X`` (median and 10 % trimmed mean of C_S over the other steps), ``surprisal_X`` (mean
``-log p`` of the observed outcome over the other steps: claim 5's statistic). The epoch means
``mean_cs_X`` / ``mean_abs_cu`` stay, but they are floor-dependent (set by ``surprise.p_floor`` /
``v_floor`` wherever an impossible outcome occurs).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pandas as pd

from acslwl_jax.output import claims as claims_lib
from acslwl_jax.output.claims import marginal_bt_table  # noqa: F401  (public here too)
from acslwl_jax.output.stats import rate
from acslwl_jax.vocab import OBS_NAMES as OBS

SURPRISE_TARGETS = (*OBS, "CU")  # floor-invariant columns: the four observations and |C_U|
FLOOR_INVARIANT = ("reject_share", "n_impossible", "cs_median", "cs_trimmed", "surprisal")

SEED_COLUMNS = (
    ["seed", "epoch", "epoch_active", "hv_active", "steps", "reached", "bumps", "right_share",
     "aside_share", "mean_forward", "n_latent", "first_latent_step", "detected"]
    + [f"related_{v}" for v in OBS] + ["related_set"]
    + [f"reject_at_latent_{v}" for v in OBS] + [f"pooled_z_{v}" for v in OBS]
    + [f"n_reject_{v}" for v in OBS] + [f"mean_cs_{v}" for v in OBS]
    + ["mean_abs_cu", "mean_cu", "hv_added", "em_ran", "em_iterations", "em_loglik",
       "em_marginal_loglik", "cpt_change", "stopped", "detect_epoch", "structure_set"]
    + ["visited_tv", "visited_tv_either", "policy_change", "stop_metric", "stop_epoch", "fence_steps"]
    + [f"{stat}_{v}" for stat in FLOOR_INVARIANT for v in SURPRISE_TARGETS]
)
STEP_COLUMNS = (
    ["seed", "epoch", "t", "active", "x", "y", "x_next", "y_next"]
    + list(OBS) + [f"{v}_next" for v in OBS]
    + ["sf", "sa", "forward", "aside", "bumped", "utility", "meu", "c_u", "ip_hv", "hv_prob"]
    + [f"cs_{v}" for v in OBS] + [f"s_{v}" for v in OBS] + [f"p_{v}" for v in OBS]
    + [f"reject_{v}" for v in OBS] + ["latent", "reached"]
)


def set_name(mask: Iterable[bool]) -> str:
    """Name of a variable set from a bool[4] mask, e.g. ``"D+BT"``; ``"none"`` when empty."""
    names = [v for v, m in zip(OBS, mask, strict=True) if m]
    return "+".join(names) if names else "none"


def seeds_table(result, seed_offset: int | None = None) -> pd.DataFrame:
    """One row per (seed, epoch) from a :class:`~acslwl_jax.engine.experiment.BatchResult`.

    ``seed`` is the global seed index: ``seed_offset`` + row (default ``result.seed_start``).
    """
    if seed_offset is None:
        seed_offset = getattr(result, "seed_start", 0)
    final = result.final
    t_max = result.traces.active.shape[-1] if result.traces is not None else None
    return _rows(result.summary, np.asarray(final.detect_epoch), np.asarray(final.related) &
                 np.asarray(final.hv_on)[:, None], np.asarray(final.stop_epoch), t_max, seed_offset)


def control_table(result, seed_offset: int | None = None) -> pd.DataFrame:
    """The no-fence control's rows (one per seed, epoch 0); empty when the run had no control."""
    if seed_offset is None:
        seed_offset = getattr(result, "seed_start", 0)
    c = result.control
    if c is None:
        return pd.DataFrame(columns=SEED_COLUMNS)
    added = np.asarray(c.hv_added)[:, 0]
    detect = np.where(added, 0, -1)
    structure = np.asarray(c.related)[:, 0] & added[:, None]
    return _rows(c, detect, structure, np.full(added.shape, -1), None, seed_offset)


def _rows(s, detect_epoch, structure, stop_epoch, t_max, seed_offset) -> pd.DataFrame:
    n_seeds, n_epochs = np.asarray(s.steps).shape
    seed = np.repeat(np.arange(n_seeds) + seed_offset, n_epochs)
    epoch = np.tile(np.arange(n_epochs), n_seeds)
    cols: dict[str, np.ndarray] = {"seed": seed, "epoch": epoch}
    flat = lambda a: np.asarray(a).reshape(n_seeds * n_epochs, *np.asarray(a).shape[2:])  # noqa: E731
    for name in ("epoch_active", "hv_active", "steps", "reached", "bumps", "right_share",
                 "aside_share", "mean_forward", "n_latent", "first_latent_step", "detected"):
        cols[name] = flat(getattr(s, name))
    fl = cols["first_latent_step"]
    if t_max is not None:
        cols["first_latent_step"] = np.where(fl >= t_max, -1, fl)
    cols["first_latent_step"] = np.where(cols["n_latent"] > 0, cols["first_latent_step"], -1)
    related = flat(s.related)
    for i, v in enumerate(OBS):
        cols[f"related_{v}"] = related[:, i]
    cols["related_set"] = np.array([set_name(m) for m in related])
    for field, prefix in (("reject_at_latent", "reject_at_latent_"), ("pooled_z", "pooled_z_"),
                          ("n_reject", "n_reject_"), ("mean_cs", "mean_cs_")):
        arr = flat(getattr(s, field))
        for i, v in enumerate(OBS):
            cols[prefix + v] = arr[:, i]
    for name in ("mean_abs_cu", "mean_cu", "hv_added", "em_ran", "em_iterations", "em_loglik",
                 "em_marginal_loglik", "cpt_change", "stopped", "visited_tv", "visited_tv_either", "policy_change",
                 "stop_metric", "fence_steps"):
        cols[name] = flat(getattr(s, name))
    cols["detect_epoch"] = np.repeat(np.asarray(detect_epoch), n_epochs)
    cols["stop_epoch"] = np.repeat(np.asarray(stop_epoch), n_epochs)
    cols["structure_set"] = np.repeat(np.array([set_name(m) for m in structure]), n_epochs)
    for stat in FLOOR_INVARIANT:
        arr = flat(getattr(s, stat))
        for i, v in enumerate(SURPRISE_TARGETS):
            cols[f"{stat}_{v}"] = arr[:, i]
    df = pd.DataFrame(cols)
    return df[SEED_COLUMNS]


def steps_table(result, seed_offset: int | None = None) -> pd.DataFrame:
    """One row per (seed, epoch, step) of the traced seeds (``seed``: global index, as above)."""
    if seed_offset is None:
        seed_offset = getattr(result, "seed_start", 0)
    tr = result.traces
    if tr is None:
        return pd.DataFrame(columns=STEP_COLUMNS)
    n, e, t = tr.active.shape
    m = n * e * t
    r = lambda a: np.asarray(a).reshape(m, *np.asarray(a).shape[3:])  # noqa: E731
    cols = {
        "seed": np.repeat(np.arange(n) + seed_offset, e * t),
        "epoch": np.tile(np.repeat(np.arange(e), t), n),
        "t": np.tile(np.arange(t), n * e),
        "active": r(tr.active),
    }
    pos, pos_next = r(tr.pos), r(tr.pos_next)
    cols.update(x=pos[:, 0], y=pos[:, 1], x_next=pos_next[:, 0], y_next=pos_next[:, 1])
    x, xn = r(tr.x), r(tr.x_next)
    for i, v in enumerate(OBS):
        cols[v] = x[:, i]
    for i, v in enumerate(OBS):
        cols[f"{v}_next"] = xn[:, i]
    a, av = r(tr.action), r(tr.action_value)
    cols.update(sf=a[:, 0], sa=a[:, 1], forward=av[:, 0], aside=av[:, 1], bumped=r(tr.bumped),
                utility=r(tr.utility), meu=r(tr.meu), c_u=r(tr.c_u), ip_hv=r(tr.ip_hv),
                hv_prob=r(tr.hv_prob))
    for field, prefix in (("c_s", "cs_"), ("s", "s_"), ("p_value", "p_"), ("reject", "reject_")):
        arr = r(getattr(tr, field))
        for i, v in enumerate(OBS):
            cols[prefix + v] = arr[:, i]
    cols.update(latent=r(tr.latent), reached=r(tr.reached))
    return pd.DataFrame(cols)[STEP_COLUMNS]


def summarise_run(seeds: pd.DataFrame, final_hv: np.ndarray, final_bt: np.ndarray,
                  structure: np.ndarray, hv_visits: np.ndarray | None = None,
                  control: pd.DataFrame | None = None, world=None, hv_error=None, hv_card: int = 2,
                  structure2: np.ndarray | None = None) -> dict:
    """The cross-seed summary the paper reports (SPEC §7), as measured.

    Args:
      seeds: the seeds table (the columns of ``stream.SUMMARY_COLUMNS`` suffice; ``related_set`` str,
        object or categorical). Read one column at a time through boolean row masks: no copy of
        the table, whole or row-masked, is made (a million seeds of 10 epochs are 1.6 GB of it).
      final_hv: float[n_seeds, 5, 11, 2, 2] final P(HV=1 | x_t) per seed.
      final_bt: float[n_seeds, 2, 2, 5, 11, 2] final BT CPT per seed.
      structure: bool[n_seeds, 4] final HV parents (= children) per seed (all False without HV).
      hv_visits: optional float[n_seeds, 5, 11, 2, 2], transitions per state in the last fit's data.
      control: optional no-fence control rows (:func:`control_table`).
      world: a model-world run's :class:`~acslwl_jax.output.recovery.WorldTruth` (None: the detour world).
      hv_error: with ``world``, the per-seed ``(learned, uninformed)`` HV-table errors
        (:func:`acslwl_jax.output.recovery.hv_table_error`), or None.
      hv_card: K, the HV's cardinality (``em.hv_card``): with K > 2 ``final_hv`` is ``P(HV != 0 | x_t)``
        and ``final_bt`` the binary view (``output.stream.binary_bt``) the claims read.
      structure2: ``em.max_hidden = 2`` only: bool[n_seeds, 4], the second HV's parents (= children) per
        seed (all False without it); gives ``second_hv``.

    Returns:
      a JSON-able dict; ``claims`` (SPEC §7 on the final model, :func:`acslwl_jax.output.claims.evaluate`),
      ``claims_first`` (the same at the first epoch with the HV), ``convergence`` (``{converged_share,
      not_converged_share, median_epochs, ...}``) and ``learning_curve`` included; ``before`` is epoch 0,
      ``after`` each seed's final epoch (as for the claims), ``after_first`` its first epoch with the HV.
      With ``world``: ``recovery`` and ``world_truth``, and empty ``claims`` / ``claims_first``.

    Raises:
      acslwl_jax.output.claims.ImplementationCheckError: claim 3's check fails (an engine bug).
    """
    # Row subsets are boolean masks and each summary reads its columns one at a time through them
    # (_behaviour): no masked copy of the whole table (ten million rows for a million seeds).
    epoch = seeds["epoch"].to_numpy()
    first = epoch == 0
    n = int(np.count_nonzero(first))
    grid = claims_lib.seed_epoch_grid(seeds)  # (n_seeds, n_epochs) when in (seed, epoch) order
    if grid is not None:  # groupby("seed").any() without the groupby's codes and hash table
        detected_any = seeds["detected"].to_numpy().reshape(grid).any(axis=1)
    else:
        detected_any = seeds.groupby("seed")["detected"].any().to_numpy()
    hv_on = structure.any(axis=1)
    out: dict = {"n_seeds": n}
    out["detection_rate_epoch0"] = rate(_column(seeds, "detected", first).to_numpy())
    out["detection_rate_any_epoch"] = rate(detected_any)
    out["hv_added_rate"] = rate(hv_on)
    names = np.array([set_name(m) for m in structure])
    sets = {}
    for name in sorted(set(names)):
        sets[name] = rate(names == name)
    out["structure_sets"] = sets
    if structure2 is not None:  # em.max_hidden = 2
        structure2 = np.asarray(structure2, bool)
        names2 = np.array([set_name(m) for m in structure2])
        out["second_hv"] = {"added_rate": rate(structure2.any(axis=1)),
                            "structure_sets": {k: rate(names2 == k) for k in sorted(set(names2))}}
    # str, object or categorical alike (the streamed summary reads it back as a categorical)
    related0 = np.asarray(_column(seeds, "related_set", first).to_numpy(), dtype=object)
    out["related_sets_epoch0"] = {k: rate(related0 == k) for k in sorted(pd.unique(related0))}
    # Learned P(HV=1 | BT_t, D_t) over seeds whose structure is exactly {BT, D}.
    exact = structure[:, 0] & structure[:, 2] & ~structure[:, 1] & ~structure[:, 3]
    if exact.any():
        table = np.asarray(final_hv)[exact][:, :, 0, :, 0]  # [k, d, bt]
        out["hv_table_bt_d"] = {
            "n_seeds": int(exact.sum()),
            "index": "P(HV=1 | BT_t=bt, D_t=d) as [bt][d]",
            "mean": np.moveaxis(table.mean(0), 0, 1).tolist(),
            "q05": np.moveaxis(np.quantile(table, 0.05, axis=0), 0, 1).tolist(),
            "q95": np.moveaxis(np.quantile(table, 0.95, axis=0), 0, 1).tolist(),
        }
    else:
        out["hv_table_bt_d"] = {"n_seeds": 0}
    bt = marginal_bt_table(np.asarray(final_bt, np.float64))  # [n, h, bt, bt'] (as claim 4 and the stream)
    with_bt = structure[:, 2]
    out["bt_marginal_before"] = bt[:, 0].mean(0).tolist() if n else None
    out["bt_marginal_hv1"] = bt[with_bt][:, 1].mean(0).tolist() if with_bt.any() else None
    out["bt_marginal_index"] = "[bt_t][bt_t+1], uniform over the 55 actions"
    # Behaviour before (epoch 0) and after learning: each seed's final epoch (its convergence epoch,
    # or the last one) with the HV on, as the claims define it; and its first epoch with the HV.
    hv_active = np.asarray(seeds["hv_active"].to_numpy(), dtype=bool)
    after = claims_lib.after_rows(seeds, claims_lib.FINAL)
    after_first = claims_lib.after_rows(seeds, claims_lib.FIRST)
    n_after = int(np.count_nonzero(after))
    # Every epoch played with the HV (the last epoch alone can sit on one phase of an oscillation), and
    # groupby("epoch")'s groups: the epochs in order, each epoch's rows in table order.
    masks = {"before": first, "after": after if n_after else None,
             "after_first": after_first if after_first.any() else None,
             "with_hv_all_epochs": hv_active if hv_active.any() else None,
             **{("epoch", int(e)): epoch == e for e in np.unique(epoch)}}
    behaviour = _behaviours(seeds, {k: m for k, m in masks.items() if m is not None})
    out["before"] = behaviour["before"]
    out["after"] = behaviour.get("after")
    out["after_n_seeds"] = n_after
    out["after_first"] = behaviour.get("after_first")
    out["with_hv_all_epochs"] = behaviour.get("with_hv_all_epochs")
    out["per_epoch"] = {e: behaviour[("epoch", e)] for e in (k[1] for k in masks if isinstance(k, tuple))}
    if control is not None and len(control):
        out["control_no_fence"] = {"detection_rate": rate(control.detected.to_numpy()),
                                   **_behaviour(control)}
    out["convergence"] = claims_lib.convergence(seeds)
    out["learning_curve"] = claims_lib.learning_curve(seeds)
    if world is not None:  # the model world: recovery of the known truth instead of the detour claims
        from acslwl_jax.output import recovery

        out["world_truth"] = recovery.truth_record(world)
        out["recovery"] = recovery.as_records(recovery.evaluate(seeds, structure, world, hv_error))
        out["claims"], out["claims_first"], out["claims_last"] = [], [], []
        return out
    for after_epoch, key in claims_lib.SUMMARY_KEYS.items():
        out[key] = claims_lib.as_records(claims_lib.evaluate(seeds, final_hv, final_bt, structure, hv_visits,
                                                             control, after_epoch, hv_card))
    return out


BEHAVIOUR_KEYS = (["bumps", "steps", "fence_steps", "right_share", "aside_share", "mean_forward"]
                  + [f"mean_cs_{v}" for v in OBS] + ["mean_abs_cu", "n_latent"]
                  + [f"{stat}_{v}" for stat in FLOOR_INVARIANT for v in SURPRISE_TARGETS])


def _column(df: pd.DataFrame, key: str, mask: np.ndarray | None = None) -> pd.Series:
    """``df[key]`` at the rows of the boolean ``mask`` (all rows without one), in table order: the
    values (and dtype) of ``df[mask][key]`` without copying the other columns."""
    col = df[key]
    return col if mask is None else pd.Series(col.array[mask], name=key)


def _behaviour(df: pd.DataFrame, mask: np.ndarray | None = None) -> dict:
    """Means (± sem) of the behaviour and surprise columns over the rows of ``mask`` (all rows
    without one); each column is taken alone (:func:`_column`), so the same values in the same order
    as ``df[mask]`` give the same sums. ``mean_cs_*`` and ``mean_abs_cu`` are floor-dependent (see
    the module docstring); ``cs_median_*`` etc. are not."""
    return _behaviours(df, {None: mask})[None]


def _behaviours(df: pd.DataFrame, masks: dict) -> dict:
    """:func:`_behaviour` of ``df`` over each of ``masks`` (name -> bool[rows] or None), column by column:
    each column is read once for all the masks (``df`` may read its columns from a file when asked,
    :class:`acslwl_jax.output.stream.ParquetColumns`). Returns name -> the :func:`_behaviour` dict."""
    out: dict = {name: {} for name in masks}
    sizes = {name: len(df) if m is None else int(np.count_nonzero(m)) for name, m in masks.items()}
    for k in BEHAVIOUR_KEYS:
        if k not in df.columns:
            continue
        for name, mask in masks.items():
            col, n = _column(df, k, mask), sizes[name]
            out[name][k] = {"mean": float(col.mean()),
                            "sem": float(col.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0}
    for name, mask in masks.items():
        out[name]["floor_dependent"] = [f"mean_cs_{v}" for v in OBS] + ["mean_abs_cu"]
        out[name]["reached"] = rate(_column(df, "reached", mask).to_numpy())
    return out


def override_columns(df: pd.DataFrame) -> list[str]:
    """The columns of an aggregate table that come from overrides (dotted config keys)."""
    return [c for c in df.columns if "." in c]


def swept_columns(df: pd.DataFrame) -> list[str]:
    """Override columns that take more than one value across the table's jobs."""
    return [c for c in override_columns(df) if df[c].astype(str).nunique(dropna=False) > 1]
