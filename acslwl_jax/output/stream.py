"""Streaming run outputs: a run's tables and per-seed CPTs written chunk by chunk.

With ``experiment.chunk_size`` the engine hands every chunk of seeds to a sink
(``experiment.run_phase2(..., sink=...)``) instead of concatenating all chunks in memory;
:class:`StreamWriter` is that sink. Per chunk it appends

* the chunk's rows of ``seeds.parquet`` and ``steps.parquet`` as parquet row groups
  (``pyarrow.parquet.ParquetWriter``; the schema and data dictionary of
  :func:`acslwl_jax.output.schema.to_arrow`);
* the chunk's final models as one CPT shard ``cpts/part-NNNNNN.npz`` (the arrays of ``cpts.npz``,
  :data:`CPT_KEYS`, for the chunk's seeds, ``seed`` holding their global indices);

and keeps in memory only the CPT slices the run summary needs
(:func:`acslwl_jax.output.tables.summarise_run`, :func:`summary_arrays`): the
``P(HV=1 | BT_t, D_t)`` slice of the HV CPT (10 numbers per seed), the action-averaged BT CPT
(8 numbers), the structure (4) and the visit counts summed over HA_t and TVF_t (10), ~148 bytes per
seed instead of the full CPTs (70 KB per seed). No table rows are kept: at :meth:`StreamWriter.close`,
after the chunk loop and once the files are closed, the summary reads the seeds-table columns it
needs (:data:`SUMMARY_COLUMNS`, ~176 bytes per seed and epoch: 1.8 GB for a million seeds of 10
epochs) back from ``seeds.parquet`` and ``control.parquet`` a column at a time, row group by row
group (:class:`ParquetColumns`: six key columns and the last four others held). So during the chunk
loop the memory of a run grows with ``chunk_size`` and by ~148 bytes per seed with ``n_seeds``; the
summary then holds a few columns, not all of them (on a synthetic million-seed run, 1,487 MiB peak
instead of 2,857 MiB: ``benchmarks/summary_peak.py``). The files and the summary
are those of the in-memory path (``tests/test_stream.py``): the same rows, the same CPTs, the same
summary.

Read the CPTs of either layout (one ``cpts.npz`` or the shards) with :func:`read_cpts`.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from acslwl_jax.output import store, tables

CPT_KEYS = ("hv", "cpt_D", "cpt_HA", "cpt_BT", "cpt_TVF", "structure", "detect_epoch", "seed", "hv_visits",
            "stop_epoch")
CPT_KEYS_K = ("hv_values", "cpt_BT_binary")  # also written when em.hv_card > 2 (cpt_arrays)
CPT_KEYS_TWO = ("hv2", "structure2", "detect2_epoch")  # also written when em.max_hidden = 2 (cpt_arrays)
CPT_DIR = "cpts"
SUMMARY_COLUMNS = ("seed", "epoch", "detected", "related_set", "hv_active", "reached", "bumps", "steps",
                   "right_share", "aside_share", "mean_forward", "mean_cs_D", "mean_cs_HA", "mean_cs_BT",
                   "mean_cs_TVF", "mean_abs_cu", "n_latent",
                   # the claims (output/claims.py), the convergence and the floor-invariant means
                   "detect_epoch", "stop_epoch", "fence_steps",
                   *(f"{stat}_{v}" for stat in tables.FLOOR_INVARIANT for v in tables.SURPRISE_TARGETS))


def cpt_arrays(batch) -> dict[str, np.ndarray]:
    """The arrays of ``cpts.npz`` of a :class:`~acslwl_jax.engine.experiment.BatchResult` (or chunk).

    ``hv`` float[n, 5, 11, 2, 2], ``P(HV != 0 | x)`` (``P(HV = 1 | x)`` for the paper's binary HV);
    ``cpt_X`` float[n, |X|, |X|, 5, 11, K]; ``structure`` bool[n, 4] (the final HV parents = children);
    ``detect_epoch`` int[n]; ``seed`` int[n] (global indices). With ``em.hv_card = K > 2`` also
    ``hv_values`` float[n, 5, 11, 2, 2, K - 1], ``P(HV = k | x)`` for k = 1..K-1.

    With ``em.max_hidden = 2`` (``final.second`` set) the CPTs are in the joint layout of two binary HVs
    (K = 4 slots, ``j = h1 + 2 h2``, ``hv_values`` the joint ``P(j | x)``), and ``hv`` is HV1's
    ``P(HV1 = 1 | x)``, so that the claims read HV1 as the paper's binary HV; also ``hv2`` float[n, 5,
    11, 2, 2] (``P(HV2 = 1 | x)``), ``structure2`` bool[n, 4] (HV2's parents = children, all False
    without HV2), ``detect2_epoch`` int[n] (-1: none) and ``cpt_BT_binary``, HV1's view of the BT table
    (:func:`first_hv_bt`).
    """
    final = batch.final
    structure = np.asarray(final.related) & np.asarray(final.hv_on)[:, None]
    n = structure.shape[0]
    cpts = [np.asarray(c) for c in final.model.cpts]
    hv, binary = np.asarray(final.model.hv), cpts[0].shape[-1] == 2  # ddn.active_probability, host side
    out = {"hv": hv if binary else hv.sum(axis=-1), "cpt_D": cpts[0], "cpt_HA": cpts[1],
           "cpt_BT": cpts[2], "cpt_TVF": cpts[3], "structure": structure,
           "detect_epoch": np.asarray(final.detect_epoch),
           "seed": np.arange(batch.seed_start, batch.seed_start + n), "hv_visits": np.asarray(final.em_visits),
           "stop_epoch": np.asarray(final.stop_epoch)}
    if not binary:
        out["hv_values"] = hv
        out["cpt_BT_binary"] = binary_bt(cpts[2], hv, out["hv_visits"])
    second = getattr(final, "second", None)
    if second is not None:  # em.max_hidden = 2: two binary HVs, j = h1 + 2 h2
        out["hv"], out["hv2"] = hv[..., 0] + hv[..., 2], hv[..., 1] + hv[..., 2]  # ddn.two_hv_marginals
        out["cpt_BT_binary"] = first_hv_bt(cpts[2], hv, out["hv_visits"])
        out["structure2"] = np.asarray(second.related) & np.asarray(second.on)[:, None]
        out["detect2_epoch"] = np.asarray(second.detect_epoch)
    return out


def claims_hv_card(cpts: dict) -> int:
    """The cardinality of the HV the claims read: 2 for two binary HVs (``hv2`` present; the claims read
    HV1), else the CPTs' last axis (``em.hv_card``)."""
    return 2 if "hv2" in cpts else int(cpts["cpt_BT"].shape[-1])


def first_hv_bt(cpt_bt: np.ndarray, hv_values: np.ndarray, visits: np.ndarray) -> np.ndarray:
    """HV1's binary view of a joint-layout BT table (``em.max_hidden = 2``; the claims read it, claim 4).

    Slice h1 mixes the joint slots ``j = h1 + 2 h2`` of HV2's two values by their share of the fit's
    data, ``m_j = sum_x n(x) P(j | x)`` (equal shares where both are 0). When BT is not a child of HV2
    the two slots are equal and the view is exact.

    Args:
      cpt_bt: float[n, 2, 2, 5, 11, 4]; hv_values: float[n, 5, 11, 2, 2, 3]; visits: float[n, 5, 11, 2, 2].
    Returns:
      float[n, 2, 2, 5, 11, 2].
    """
    t = np.asarray(cpt_bt, np.float64)
    hv_values = np.asarray(hv_values, np.float64)
    joint = np.concatenate([1.0 - hv_values.sum(axis=-1, keepdims=True), hv_values], axis=-1)  # [n, ..., 4]
    m = (np.asarray(visits, np.float64)[..., None] * joint).sum(axis=(1, 2, 3, 4))  # [n, 4]
    views = []
    for h1 in (0, 1):
        w = m[:, [h1, h1 + 2]]
        total = w.sum(axis=-1, keepdims=True)
        share = np.where(total > 0, w / np.where(total > 0, total, 1.0), 0.5)
        views.append(np.einsum("n...k,nk->n...", t[..., [h1, h1 + 2]], share))
    return np.stack(views, axis=-1).astype(np.asarray(cpt_bt).dtype)


def binary_bt(cpt_bt: np.ndarray, hv_values: np.ndarray, visits: np.ndarray) -> np.ndarray:
    """The BT table of an HV of cardinality K > 2 seen as a binary HV (inactive / active), the layout
    the claims read (SPEC §7, claim 4; docs/model-choices.md, "An HV of cardinality 3").

    Slice 0 is HV = 0; slice 1 mixes the non-zero values by their share of the fit's data,
    ``m_k = sum_x n(x) P(HV=k | x) / sum_x n(x) P(HV != 0 | x)`` (``n`` the states the fit saw; equal
    shares where that is 0): ``T_active = sum_k m_k T[..., k]``.

    Args:
      cpt_bt: float[n, 2, 2, 5, 11, K]; hv_values: float[n, 5, 11, 2, 2, K - 1]; visits: float[n, 5, 11, 2, 2].
    Returns:
      float[n, 2, 2, 5, 11, 2].
    """
    cpt_bt, hv_values = np.asarray(cpt_bt, np.float64), np.asarray(hv_values, np.float64)
    n_x = np.asarray(visits, np.float64)[..., None]
    used = (n_x * hv_values).sum(axis=(1, 2, 3, 4))  # [n, K - 1]
    total = used.sum(axis=-1, keepdims=True)
    share = np.where(total > 0, used / np.where(total > 0, total, 1.0), 1.0 / used.shape[-1])
    active = np.einsum("n...k,nk->n...", cpt_bt[..., 1:], share)
    return np.stack([cpt_bt[..., 0], active], axis=-1).astype(np.asarray(cpt_bt).dtype)


def claims_bt(cpts: dict) -> np.ndarray:
    """The BT table the claims read: ``cpt_BT`` for a binary HV, ``cpt_BT_binary`` (:func:`binary_bt`)
    for an HV of cardinality K > 2."""
    return cpts["cpt_BT_binary"] if "cpt_BT_binary" in cpts else cpts["cpt_BT"]


def summary_arrays(cpts: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CPT arrays :func:`tables.summarise_run` reads, reduced to ~108 bytes per seed.

    Returns ``(hv, bt, structure)`` where ``hv`` keeps only ``[:, :, 0:1, :, 0:1]`` (the summary's
    ``P(HV=1 | BT_t, D_t)`` at HA_t = 0, TVF_t = 0) and ``bt`` is the BT CPT averaged over the 55
    actions in float64 with the axes kept (``mean(axis=(-3, -2), keepdims=True)``); passed to
    ``summarise_run`` they give exactly the summary of the full arrays (the same per-seed float64 means,
    which claim 4's medians read bit for bit).
    """
    hv = np.ascontiguousarray(cpts["hv"][:, :, 0:1, :, 0:1])
    bt = np.asarray(claims_bt(cpts), np.float64).mean(axis=(-3, -2), keepdims=True)
    return hv, bt, np.asarray(cpts["structure"], bool)


def read_summary_columns(path: os.PathLike, columns: Sequence[str] = SUMMARY_COLUMNS,
                         batch_rows: int = 1 << 16) -> pd.DataFrame:
    """The :data:`SUMMARY_COLUMNS` of a seeds-schema parquet file (``seeds.parquet``, ``control.parquet``).

    The rows and dtypes of ``pd.read_parquet(path)[list(columns)]``, except ``related_set``: a
    categorical (one byte per row, not one string per row; ``summarise_run`` reads it as strings).
    Read ``batch_rows`` rows (whole row groups) at a time into arrays allocated once for the whole
    file, so reading peaks at about one copy of the columns (``pq.read_table`` then ``to_pandas``
    peaks near three: the decoded table, the parquet reader's buffers and the frame). ``columns``:
    numeric and bool columns, and ``related_set``.
    """
    import pyarrow.parquet as pq

    columns = list(columns)
    with pq.ParquetFile(path, read_dictionary=["related_set"]) as pf:
        n = pf.metadata.num_rows
        dtypes = pf.schema_arrow.empty_table().select(columns).to_pandas().dtypes
        out: dict[str, np.ndarray] = {}
        for c in columns:
            out[c] = np.empty(n, np.int32 if isinstance(dtypes[c], pd.CategoricalDtype) else dtypes[c])
        categories: dict[str, int] = {}  # set name -> code, in order of first appearance
        pos = 0
        for run in _row_group_runs(pf.metadata, batch_rows):  # iter_batches' read-ahead keeps more memory
            part = pf.read_row_groups(run, columns=columns)
            for c in columns:
                at = pos
                for chunk in part.column(c).chunks:
                    m = len(chunk)
                    if chunk.null_count:
                        raise ValueError(f"{path}: column {c} has missing values")
                    if isinstance(dtypes[c], pd.CategoricalDtype):  # this chunk's dictionary -> the codes
                        remap = np.array([categories.setdefault(v, len(categories))
                                          for v in chunk.dictionary.to_pylist()], np.int32)
                        out[c][at:at + m] = remap[chunk.indices.to_numpy(zero_copy_only=False)]
                    else:
                        out[c][at:at + m] = chunk.to_numpy(zero_copy_only=False)
                    at += m
            pos += part.num_rows
            del part
    assert pos == n, (path, pos, n)
    for c in columns:
        if isinstance(dtypes[c], pd.CategoricalDtype):
            out[c] = pd.Categorical.from_codes(out[c].astype(np.int8 if len(categories) < 128 else np.int32),
                                               categories=list(categories))
    return pd.DataFrame(out, copy=False)


class ParquetColumns:
    """The summary's view of a seeds-schema parquet file: a column is read when it is asked for.

    A read-only stand-in for the frame :func:`read_summary_columns` returns, for
    :func:`acslwl_jax.output.tables.summarise_run` and :func:`acslwl_jax.output.claims.evaluate`:
    ``frame[name]`` and ``frame.name`` give the column as a Series (the rows and dtype of
    :func:`read_summary_columns`, ``related_set`` a categorical), read row group by row group;
    ``frame[[names]]`` a DataFrame of those; ``len``, ``columns`` and ``in`` as for a DataFrame.
    The columns of ``pinned`` (the row keys and the per-seed epochs, read by every claim) stay in
    memory once read, and of the others the last ``keep``: the summary of a million seeds holds a few
    columns of its ten million rows, not all of them (:func:`read_summary_columns` of every column:
    1.6 GB at 45 columns).
    """

    PINNED = ("seed", "epoch", "detected", "hv_active", "detect_epoch", "stop_epoch")

    def __init__(self, path: os.PathLike, columns: Sequence[str] = SUMMARY_COLUMNS, keep: int = 4,
                 batch_rows: int = 1 << 16, pinned: Sequence[str] = PINNED):
        import pyarrow.parquet as pq

        self.path, self._names, self._keep, self._rows = pathlib.Path(path), list(columns), keep, batch_rows
        meta = pq.read_metadata(self.path)
        missing = sorted(set(self._names) - set(meta.schema.to_arrow_schema().names))
        if missing:
            raise ValueError(f"{self.path}: no column(s) {', '.join(missing)}")
        self._len = meta.num_rows
        self._cache: dict[str, pd.Series] = {}  # the unpinned columns, least recently used first
        self._pinned = {k: None for k in pinned if k in self._names}
        self.reads = 0  # columns read from the file (a test counts them)

    @property
    def columns(self) -> pd.Index:
        return pd.Index(self._names)

    def __len__(self) -> int:
        return self._len

    def __contains__(self, name) -> bool:
        return name in self._names

    def __getattr__(self, name: str):
        if name.startswith("_") or name not in self.__dict__.get("_names", ()):
            raise AttributeError(name)
        return self[name]

    def __getitem__(self, key):
        if isinstance(key, list):
            return pd.DataFrame({k: self[k] for k in key})
        if key not in self._names:
            raise KeyError(key)
        if key in self._pinned:
            if self._pinned[key] is None:
                self._pinned[key] = read_summary_columns(self.path, [key], batch_rows=self._rows)[key]
                self.reads += 1
            return self._pinned[key]
        if key in self._cache:
            self._cache[key] = self._cache.pop(key)  # most recently used last
            return self._cache[key]
        col = read_summary_columns(self.path, [key], batch_rows=self._rows)[key]
        self.reads += 1
        self._cache[key] = col
        while len(self._cache) > self._keep:
            self._cache.pop(next(iter(self._cache)))
        return col


def _row_group_runs(meta, rows: int) -> list[list[int]]:
    """The file's row groups in order, in runs of about ``rows`` rows (at least one group each)."""
    runs: list[list[int]] = [[]]
    n = 0
    for i in range(meta.num_row_groups):
        if runs[-1] and n + meta.row_group(i).num_rows > rows:
            runs.append([])
            n = 0
        runs[-1].append(i)
        n += meta.row_group(i).num_rows
    return [r for r in runs if r]


def visits_input(cpts: dict) -> np.ndarray:
    """``hv_visits`` summed over HA_t and TVF_t (axes kept): all that claim 3 reads of it."""
    return np.asarray(cpts["hv_visits"]).sum(axis=(2, 4), keepdims=True)


class StreamWriter:
    """Sink of the engine's chunks: appends parquet row groups and CPT shards into ``directory``.

    Usage::

        writer = StreamWriter(rd.staging)          # e.g. a RunDirectory's staging folder
        batch = experiment.run_phase2(..., sink=writer.add)
        summary = writer.close()                   # seeds.parquet, steps.parquet, cpts/ complete

    Args:
      directory: where ``seeds.parquet``, ``steps.parquet`` and ``cpts/`` are written.
      world: a model-world run's :class:`~acslwl_jax.output.recovery.WorldTruth` (None: the detour
        world); each chunk's per-seed HV-table errors are then kept (16 bytes per seed).
    """

    def __init__(self, directory: os.PathLike, world=None):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._writers: dict = {}
        self._handles: list = []  # the files under the writers (a writer does not close a file it was given)
        self._part = 0
        # Per seed, for the summary (summary_arrays, visits_input): ~148 bytes. No table rows.
        self._hv: list[np.ndarray] = []
        self._bt: list[np.ndarray] = []
        self._structure: list[np.ndarray] = []
        self._visits: list[np.ndarray] = []
        self._structure2: list[np.ndarray] = []  # em.max_hidden = 2 only
        self.world = world
        self._hv_error: list[tuple[np.ndarray, np.ndarray]] = []
        self.n_seeds = 0
        self.hv_card = 2  # the HV's cardinality (em.hv_card), read from the chunks' BT table
        self.closed = False

    def _append(self, name: str, df: pd.DataFrame, schema_name: str | None = None) -> None:
        import pyarrow.parquet as pq

        from acslwl_jax.output import schema

        table = schema.to_arrow(df, schema_name or name)
        writer = self._writers.get(name)
        if writer is None:
            # Created with O_EXCL | O_NOFOLLOW (store.create_file): never through a planted link.
            handle = store.create_file(self.dir / f"{name}.parquet")
            self._handles.append(handle)
            writer = pq.ParquetWriter(handle, table.schema)
            self._writers[name] = writer
        writer.write_table(table.cast(writer.schema))

    def add(self, chunk) -> None:
        """Write one chunk (a :class:`~acslwl_jax.engine.experiment.BatchResult` of its seeds)."""
        seeds = tables.seeds_table(chunk)
        self._append("seeds", seeds)
        if chunk.traces is not None:
            self._append("steps", tables.steps_table(chunk))
        cpts = cpt_arrays(chunk)
        self.hv_card = claims_hv_card(cpts)
        shard = self.dir / CPT_DIR / f"part-{self._part:06d}.npz"
        store.write_npz(shard, **cpts)
        self._part += 1
        if getattr(chunk, "control", None) is not None:  # the no-fence control: seeds-table columns
            self._append("control", tables.control_table(chunk), "seeds")
        self._visits.append(visits_input(cpts))
        if self.world is not None:
            from acslwl_jax.output import recovery

            self._hv_error.append(recovery.hv_table_error(cpts["hv"], cpts["hv_visits"], self.world.hv))
        hv, bt, structure = summary_arrays(cpts)
        self._hv.append(hv)
        self._bt.append(bt)
        self._structure.append(structure)
        if "structure2" in cpts:
            self._structure2.append(np.asarray(cpts["structure2"], bool))
        self.n_seeds += len(structure)

    def close(self) -> dict:
        """Finish the files and return the run summary over every seed written.

        The summary's table columns are read back from the closed ``seeds.parquet`` (and
        ``control.parquet``) a column at a time (:class:`ParquetColumns`).
        """
        if "steps" not in self._writers:  # no traced seeds: an empty table with the schema
            self._append("steps", tables.steps_table(_NoTraces()))
        for w in self._writers.values():
            w.close()
        for h in self._handles:
            h.close()
        self.closed = True
        hv, bt = np.concatenate(self._hv), np.concatenate(self._bt)
        structure, visits = np.concatenate(self._structure), np.concatenate(self._visits)
        self._hv, self._bt, self._structure, self._visits = [hv], [bt], [structure], [visits]
        seeds = ParquetColumns(self.dir / "seeds.parquet")
        control = ParquetColumns(self.dir / "control.parquet") if "control" in self._writers else None
        hv_error = None
        if self.world is not None:
            hv_error = tuple(np.concatenate([e[i] for e in self._hv_error]) for i in (0, 1))
        structure2 = np.concatenate(self._structure2) if self._structure2 else None
        return tables.summarise_run(seeds, hv, bt, structure, visits, control, world=self.world, hv_error=hv_error,
                                    hv_card=self.hv_card, structure2=structure2)

    def abort(self) -> None:
        """Close the open files after a failure (the caller discards the directory)."""
        for w in [*self._writers.values(), *self._handles]:
            try:
                w.close()
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
        self.closed = True


def run_streaming(run: Callable, directory: os.PathLike, world=None):
    """Run phase 2 with a :class:`StreamWriter` into ``directory``: ``(run's result, summary)``.

    Args:
      run: ``run(sink) -> BatchResult``, e.g. ``lambda sink: experiment.run_phase2(..., sink=sink)``.
      directory: where the tables and ``cpts/`` go (a run directory or its staging folder).
      world: a model-world run's truth (:class:`StreamWriter`), or None.

    Returns:
      what ``run`` returned (its ``timings``; no arrays) and the run summary (``summary.json``).
    """
    writer = StreamWriter(directory, world=world)
    try:
        result = run(writer.add)
        summary = writer.close()
    except BaseException:
        writer.abort()
        raise
    return result, summary


class _NoTraces:
    traces = None
    seed_start = 0


def read_cpts(run_dir: os.PathLike, keys: Sequence[str] | None = None,
              seeds: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """The final CPT arrays of a run directory, from ``cpts.npz`` or the shards ``cpts/part-*.npz``.

    Args:
      run_dir: a run directory.
      keys: the arrays to read (default all of :data:`CPT_KEYS` present); ``seed`` is always read.
      seeds: optional global seed indices to keep (shards without any are skipped unread).

    Returns:
      ``{key: array}`` with leading axis over the kept seeds in global order.
    """
    d = pathlib.Path(run_dir)
    files = [d / "cpts.npz"] if (d / "cpts.npz").is_file() else sorted((d / CPT_DIR).glob("part-*.npz"))
    if not files:
        raise FileNotFoundError(f"{d} has neither cpts.npz nor {CPT_DIR}/part-*.npz")
    want = None if seeds is None else np.asarray(sorted(set(int(s) for s in seeds)))
    parts: dict[str, list] = {}
    for f in files:
        with np.load(f) as z:
            seed = z["seed"] if "seed" in z.files else None
            if seed is None:  # written before the seed array existed: rows are seeds 0..n-1
                seed = np.arange(z[z.files[0]].shape[0])
            sel = slice(None) if want is None else np.isin(seed, want)
            if want is not None and not np.any(sel):
                continue
            for k in (keys or z.files):
                if k in z.files or k == "seed":
                    parts.setdefault(k, []).append((seed if k == "seed" else z[k])[sel])
            if "seed" not in (z.files if keys is None else keys):  # asked for, or written before it existed
                parts.setdefault("seed", []).append(seed[sel])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.argsort(out["seed"], kind="stable")
    return {k: v[order] for k, v in out.items()}
