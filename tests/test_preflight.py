"""Checks before compute: the memory estimate proposes a chunk size, or says n_seeds is too large;
the disk estimate fails on a full output (issue 13, case 5 and 6)."""

import shutil

import pytest

from acslwl_jax import preflight
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.output import store

GiB = 2**30


def test_a_run_that_fits_passes():
    cfg = load_config(overrides={"experiment.n_seeds": 1024})
    assert 0 < preflight.estimate_peak_bytes(cfg) < 8 * GiB
    preflight.check_memory(cfg, available=8 * GiB)  # raises ConfigError when it does not fit


def test_too_big_a_chunk_proposes_one_that_fits():
    cfg = load_config(overrides={"experiment.n_seeds": 200_000})
    with pytest.raises(ConfigError) as err:
        preflight.check_memory(cfg, available=16 * GiB)
    assert err.value.key == "experiment.chunk_size"
    proposed = int(str(err.value).split("experiment.chunk_size=")[2].split()[0])
    assert proposed % preflight.LANES == 0 and proposed > 0
    fits = load_config(overrides={"experiment.n_seeds": 200_000, "experiment.chunk_size": proposed})
    preflight.check_memory(fits, available=16 * GiB)  # the proposal is accepted
    too_big = load_config(overrides={"experiment.n_seeds": 200_000, "experiment.chunk_size": proposed + 4096})
    with pytest.raises(ConfigError):
        preflight.check_memory(too_big, available=16 * GiB)


def test_too_many_seeds_for_any_chunk_names_n_seeds():
    cfg = load_config(overrides={"experiment.n_seeds": 1_000_000_000})
    with pytest.raises(ConfigError, match=r"experiment.n_seeds=1000000000: .*at most about \d+ seeds"):
        preflight.check_memory(cfg, available=16 * GiB)


def test_the_estimate_grows_with_seeds_steps_and_precision():
    # em.data=epoch in the base: the default (cumulative) keeps every epoch's transitions for EM.
    base = load_config(overrides={"experiment.n_seeds": 1024, "em.data": "epoch"})
    more = [load_config(overrides={"experiment.n_seeds": 1024, "em.data": "epoch", **o}) for o in
            ({"experiment.n_seeds": 4096}, {"experiment.t_max": 400}, {"experiment.precision": "float64"},
             {"em.data": "cumulative"})]
    for cfg in more:
        assert preflight.estimate_peak_bytes(cfg) > preflight.estimate_peak_bytes(base)
    chunked = load_config(overrides={"experiment.n_seeds": 4096, "em.data": "epoch", "experiment.chunk_size": 256})
    assert preflight.estimate_peak_bytes(chunked) < preflight.estimate_peak_bytes(more[0])


def test_a_full_disk_is_refused(tmp_path, monkeypatch):
    cfg = load_config(overrides={"experiment.n_seeds": 1024})
    need = preflight.estimate_output_bytes(cfg)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10 * need, 9 * need, need - 1))
    with pytest.raises(store.RunDirError, match="free, the run needs about"):
        preflight.check_disk(cfg, tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10 * need, 8 * need, 2 * need))
    preflight.check_disk(cfg, tmp_path)
