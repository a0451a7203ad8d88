"""Peak RSS of the end-of-run summary alone, on a finished streamed run directory.

Repeats what ``StreamWriter.close`` does after the last chunk (the per-seed summary inputs from
the CPT shards, the seeds-table and control columns read back from parquet, ``summarise_run``)
in a fresh process, printing the resident set (MiB) after each stage::

    python benchmarks/summary_peak.py benchmarks/results/million-1000000/run

The shards are loaded whole here (one at a time), which the run itself does not do, so the
``hwm`` after the first stage overstates the run; the later stages are the run's.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np

from acslwl_jax.output import stream, tables


def _status(field: str) -> float:
    line = next(x for x in open("/proc/self/status") if x.startswith(field))
    return int(line.split()[1]) / 1024


def main() -> None:
    run = pathlib.Path(sys.argv[1])
    t0 = time.perf_counter()
    print("start rss MiB", round(_status("VmRSS")), flush=True)
    hv, bt, st, vis = [], [], [], []
    for p in sorted((run / stream.CPT_DIR).glob("part-*.npz")):
        with np.load(p) as z:
            c = {k: z[k] for k in z.files}
        vis.append(stream.visits_input(c))
        h, b, s = stream.summary_arrays(c)
        hv.append(h), bt.append(b), st.append(s)
    hv, bt, st, vis = map(np.concatenate, (hv, bt, st, vis))
    print("per-seed inputs rss", round(_status("VmRSS")), "hwm", round(_status("VmHWM")), flush=True)
    seeds = stream.read_summary_columns(run / "seeds.parquet")
    print("seeds columns MiB", round(seeds.memory_usage(deep=True).sum() / 2**20),
          "rss", round(_status("VmRSS")), "hwm", round(_status("VmHWM")), flush=True)
    ctrl_path = run / "control.parquet"
    control = stream.read_summary_columns(ctrl_path) if ctrl_path.is_file() else None
    print("control read rss", round(_status("VmRSS")), "hwm", round(_status("VmHWM")), flush=True)
    summary = json.loads(json.dumps(tables.summarise_run(seeds, hv, bt, st, vis, control), default=str))
    print("summary done rss", round(_status("VmRSS")), "hwm MiB", round(_status("VmHWM")),
          "s", round(time.perf_counter() - t0, 1), "n_seeds", summary.get("n_seeds"), flush=True)


if __name__ == "__main__":
    main()
