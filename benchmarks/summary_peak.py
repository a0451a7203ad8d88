"""Peak RSS of the end-of-run summary alone, on a finished streamed run directory.

Repeats what ``StreamWriter.close`` does after the last chunk (the per-seed summary inputs from
the CPT shards, the seeds-table and control columns read back from parquet, ``summarise_run``)
in a fresh process, printing the resident set (MiB) after each stage::

    python benchmarks/summary_peak.py RUN_DIR                  # as the engine does (a column at a time)
    python benchmarks/summary_peak.py RUN_DIR --reader eager   # every column read at once (before 2026-12-18)

The shards are loaded whole here (one at a time), which the run itself does not do, so the
``hwm`` after the first stage overstates the run; the later stages are the run's. A directory made
by ``--tile`` holds ``summary_arrays.npz`` (the per-seed inputs, already reduced) instead of shards.

``--tile SRC N DEST`` writes a synthetic run of N seeds into DEST: the seeds and control tables of
the streamed run SRC repeated (seed numbers continued, row groups of SRC's size), and its per-seed
summary inputs repeated; the summary of a million seeds can then be measured without running them
(the numbers in it mean nothing; the memory is that of a real run's summary of that size)::

    acslwl-run experiment.n_seeds=1024 experiment.chunk_size=512 output.dir=/tmp/src output.progress=false
    python benchmarks/summary_peak.py --tile /tmp/src 1000000 /tmp/million
    python benchmarks/summary_peak.py /tmp/million; python benchmarks/summary_peak.py /tmp/million --reader eager
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from acslwl_jax.output import stream, tables

ARRAYS = "summary_arrays.npz"


def _status(field: str) -> float:
    line = next(x for x in open("/proc/self/status") if x.startswith(field))
    return int(line.split()[1]) / 1024


def _inputs(run: pathlib.Path):
    """(hv, bt, structure, visits): the per-seed summary inputs of ``run``."""
    if (run / ARRAYS).is_file():
        with np.load(run / ARRAYS) as z:
            return z["hv"], z["bt"], z["structure"], z["visits"]
    hv, bt, st, vis = [], [], [], []
    for p in sorted((run / stream.CPT_DIR).glob("part-*.npz")):
        with np.load(p) as z:
            c = {k: z[k] for k in z.files}
        vis.append(stream.visits_input(c))
        h, b, s = stream.summary_arrays(c)
        hv.append(h), bt.append(b), st.append(s)
    return tuple(map(np.concatenate, (hv, bt, st, vis)))


def tile(src: pathlib.Path, n_seeds: int, dest: pathlib.Path) -> None:
    """A synthetic run of ``n_seeds`` seeds from the streamed run ``src`` (see the module docstring)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    dest.mkdir(parents=True, exist_ok=False)
    hv, bt, st, vis = _inputs(src)
    k = len(st)
    reps = -(-n_seeds // k)
    np.savez(dest / ARRAYS, **{name: np.concatenate([a] * reps)[:n_seeds]
                               for name, a in (("hv", hv), ("bt", bt), ("structure", st), ("visits", vis))})
    for name in ("seeds.parquet", "control.parquet"):
        if not (src / name).is_file():
            continue
        table = pq.read_table(src / name)
        group = pq.ParquetFile(src / name).metadata.row_group(0).num_rows
        seed = table.column("seed").to_numpy()
        base = seed - seed.min()
        with pq.ParquetWriter(dest / name, table.schema) as w:
            for r in range(reps):
                part = table.set_column(table.schema.get_field_index("seed"), "seed",
                                        pa.array(base + r * k, table.schema.field("seed").type))
                part = part.filter(pa.array(base + r * k < n_seeds))
                w.write_table(part, row_group_size=group)
    print(json.dumps({"dest": str(dest), "n_seeds": n_seeds, "from": str(src), "repeats": reps}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", nargs="?", help="a finished streamed run directory (or one made by --tile)")
    p.add_argument("--reader", choices=("lazy", "eager"), default="lazy",
                   help="lazy: stream.ParquetColumns (the engine); eager: read_summary_columns of every column")
    p.add_argument("--tile", nargs=3, metavar=("SRC", "N", "DEST"), help="write a synthetic run and exit")
    args = p.parse_args()
    if args.tile:
        tile(pathlib.Path(args.tile[0]), int(args.tile[1]), pathlib.Path(args.tile[2]))
        return
    run = pathlib.Path(args.run)
    t0 = time.perf_counter()
    print("start rss MiB", round(_status("VmRSS")), flush=True)
    hv, bt, st, vis = _inputs(run)
    print("per-seed inputs rss", round(_status("VmRSS")), "hwm", round(_status("VmHWM")), flush=True)
    read = stream.ParquetColumns if args.reader == "lazy" else stream.read_summary_columns
    seeds = read(run / "seeds.parquet")
    ctrl_path = run / "control.parquet"
    control = read(ctrl_path) if ctrl_path.is_file() else None
    print("tables opened rss", round(_status("VmRSS")), "hwm", round(_status("VmHWM")), flush=True)
    summary = json.loads(json.dumps(tables.summarise_run(seeds, hv, bt, st, vis, control), default=str))
    out = {"reader": args.reader, "n_seeds": summary.get("n_seeds"), "rows": len(seeds),
           "hwm_mib": round(_status("VmHWM")), "s": round(time.perf_counter() - t0, 1),
           "column_reads": getattr(seeds, "reads", None)}
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
