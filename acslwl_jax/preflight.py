"""Checks before compute: the run fits the machine's memory and the output's disk (no JAX import).

Both are estimates from the configuration alone, made before anything is traced, so a run that
cannot finish fails in a second with one line instead of after the whole computation.

Memory (calibrated on this engine: ``acslwl-run experiment.n_seeds=256`` and ``=2048``,
``experiment.max_epochs=2``, peak RSS 0.93 and 1.45 GB; the model below gives 1.0 and 1.6 GB):

* ``BASE_BYTES``: the interpreter, JAX/XLA and the compiled programs;
* per seed of a chunk (on the device): ``DEVICE_DDNS`` copies of a DDN (the carry's model, EM's
  working tables) and ``STEP_BYTES`` per step of the epoch trace and of the EM data buffer
  (``max_epochs`` times that with ``em.data=cumulative``). Since the prior is shared and EM updates
  the model in place (docs/performance.md, third round) this over-estimates: a chunk of 8,192 seeds
  of the default experiment measured 1.77 GB, the model gives 4.6 GB;
* per seed of the whole run (on the host until the files are written): the final model
  (``HOST_DDNS`` DDN) and one seeds-table row per epoch (``ROW_BYTES``); when the run streams
  (``experiment.chunk_size > 0``) only the summary's inputs (``STREAM_SEED_BYTES`` +
  ``STREAM_ROW_BYTES`` per epoch: the summary reads its columns back from ``seeds.parquet`` after the
  last chunk, ~164 B per seed and epoch).

The peak is ``BASE + chunk * device + n_seeds * host``; it must stay below the memory available
now (``MemAvailable``, or the cgroup limit when lower). When it does not, the error proposes the
largest ``experiment.chunk_size`` that fits, or says that ``n_seeds`` alone is too large (split it
into seed-range shards, ``experiment.seed_start``). The device part is counted in host memory: on a
GPU it is a conservative bound.

Disk: ``seeds.parquet``, ``steps.parquet``, ``cpts.npz`` and figures, from per-row sizes about ten
times those measured (compression varies), checked against ``shutil.disk_usage`` of the output.
"""

from __future__ import annotations

import os
import pathlib

from acslwl_jax.config import Config, ConfigError
from acslwl_jax.vocab import N_BT, N_D, N_HA, N_HV, N_SA, N_SF, N_TVF

LANES = 32  # seeds per vectorised block (engine.batching.LANES; no JAX import here)
BASE_BYTES = 900 * 2**20
DEVICE_DDNS = 3
HOST_DDNS = 1  # the final model (the final carry holds no prior: engine.experiment)
STEP_BYTES = 250
ROW_BYTES = 600
# Streamed (experiment.chunk_size > 0, acslwl_jax.output.stream): per seed of the run only the
# summary's inputs stay on the host: 17 seeds-table columns per epoch and 19 numbers per seed
# (measured: +10 MB from 8,192 to 16,384 seeds at chunk 1,024; these are about 3 times that).
STREAM_ROW_BYTES = 200
STREAM_SEED_BYTES = 200
FLOAT_BYTES = {"float32": 4, "float64": 8}


def ddn_bytes(precision: str = "float32", hv_card: int = N_HV) -> int:
    """Bytes of one DDN: P(HV | D, HA) and the four CPTs ``T_X[x', x, sf, sa, h]`` (h: ``em.hv_card`` values)."""
    n_a = N_SF * N_SA
    entries = N_D * N_HA * hv_card * 2 + sum(c * c * n_a * hv_card for c in (N_D, N_HA, N_BT, N_TVF))
    return entries * FLOAT_BYTES[precision]


def chunk_seeds(cfg: Config) -> int:
    """Seeds per jitted call: ``experiment.chunk_size`` (0 = all) rounded up to the 32-lane blocks."""
    n = cfg.experiment.chunk_size or cfg.experiment.n_seeds
    return -(-n // LANES) * LANES


def memory_model(cfg: Config, streamed: bool | None = None) -> tuple[int, int, int]:
    """``(base, bytes per seed of a chunk, bytes per seed of the run)`` (module docstring).

    Args:
      cfg: the configuration.
      streamed: the run streams its outputs (default: ``experiment.chunk_size > 0``, as acslwl-run).
    """
    ex = cfg.experiment
    streamed = ex.chunk_size > 0 if streamed is None else streamed
    scale = FLOAT_BYTES[ex.precision] / 4
    ddn = ddn_bytes(ex.precision, cfg.em.hv_card)
    steps = ex.t_max * (1 + (ex.max_epochs if cfg.em.data == "cumulative" else 1))
    device = int(DEVICE_DDNS * ddn + STEP_BYTES * scale * steps)
    if streamed:
        host = STREAM_SEED_BYTES + STREAM_ROW_BYTES * ex.max_epochs
    else:
        host = int(HOST_DDNS * ddn + ROW_BYTES * ex.max_epochs)
    return BASE_BYTES, device, host


def estimate_peak_bytes(cfg: Config) -> int:
    """Estimated peak memory of the run (bytes)."""
    base, device, host = memory_model(cfg)
    return base + chunk_seeds(cfg) * device + cfg.experiment.n_seeds * host


def available_memory() -> int | None:
    """Bytes of memory available to this process now: ``MemAvailable`` of /proc/meminfo, lowered to
    the cgroup v2 limit's headroom when there is one; None when unknown (no check)."""
    avail = None
    try:
        for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    try:
        limit = pathlib.Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(pathlib.Path("/sys/fs/cgroup/memory.current").read_text())
            room = int(limit) - used
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_memory(cfg: Config, available: int | None = None) -> None:
    """Raise ConfigError (naming ``experiment.chunk_size`` or ``experiment.n_seeds``) when the
    estimated peak does not fit ``available`` bytes (default: :func:`available_memory`)."""
    if os.environ.get("ACSLWL_SKIP_MEMORY_CHECK") == "1":
        return
    available = available_memory() if available is None else available
    if available is None:
        return
    peak = estimate_peak_bytes(cfg)
    if peak <= available:
        return
    ex = cfg.experiment
    base, device, host = memory_model(cfg, streamed=True)  # a proposed chunk_size > 0 streams
    room = available - base - ex.n_seeds * host
    chunk = (room // device) // LANES * LANES if room > 0 else 0
    need = f"needs about {_gib(peak)} of memory, {_gib(available)} is available"
    if chunk >= LANES:
        raise ConfigError("experiment.chunk_size", ex.chunk_size,
                          f"with experiment.n_seeds={ex.n_seeds} the run {need}; set "
                          f"experiment.chunk_size={chunk} or less (seeds per jitted call)")
    most = max(0, (available - base - LANES * device) // host)
    raise ConfigError("experiment.n_seeds", ex.n_seeds,
                      f"the run {need} even with the smallest chunk (the summary inputs of every seed stay in "
                      f"memory): at most about {most} seeds per run here; split the run "
                      "into seed-range shards (experiment.seed_start, +sweep=shards)")


def estimate_output_bytes(cfg: Config) -> int:
    """Estimated size of the run directory's files (bytes), about ten times the measured sizes."""
    ex = cfg.experiment
    traced = min(cfg.output.trace_seeds, ex.n_seeds)
    seeds = ex.n_seeds * ex.max_epochs * 300
    steps = traced * ex.max_epochs * ex.t_max * 450
    cpts = ex.n_seeds * 4000
    figures = 20 * 2**20 if cfg.output.figures else 0
    return 2**20 + seeds + steps + cpts + figures


def check_disk(cfg: Config, out_dir: os.PathLike) -> None:
    """Raise :class:`acslwl_jax.output.store.RunDirError` when the output's file system has less
    free space than :func:`estimate_output_bytes`."""
    from acslwl_jax.output import store

    store.check_free_space(out_dir, estimate_output_bytes(cfg))
