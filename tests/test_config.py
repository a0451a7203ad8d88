"""Configuration validation: every invalid value is rejected with one message naming its key."""

import subprocess
import sys

import pytest

from acslwl_jax.config import Config, ConfigError, detect_threshold, load_config

BAD = [
    ("surprise.alpha", 0.0),
    ("surprise.alpha", 1.0),
    ("surprise.alpha", -0.1),
    ("experiment.n_seeds", 0),
    ("experiment.n_seeds", -5),
    ("experiment.t_max", 0),
    ("experiment.max_epochs", 0),
    ("experiment.chunk_size", -1),
    ("experiment.precision", "float16"),
    ("env.agent_side", 0.0),
    ("env.agent_side", 20.0),
    ("env.start", [20.0, 7.5]),
    ("env.target", [10.0, 16.0]),
    ("env.start", [4.5, 7.5]),
    ("env.start", [1.0]),
    ("env.spike_gap", 0.0),
    ("env.spike_gap", -0.5),
    ("env.barrier_end", [6.0, 15.0]),
    ("env.barrier_end", [4.5, 1e5]),  # a fence leaving the arena (issue 13: 200k spikes)
    ("env.barrier_start", [4.5, -20.0]),
    ("env.spike_gap", 0.001),  # 13,501 spikes along the default fence
    ("env.reach_radius", 0.0),
    ("env.kind", "maze"),
    ("agent.p", 1.5),
    ("agent.p", -0.1),
    ("agent.initial_ddn", "random"),
    ("agent.initial_ddn", "file"),
    ("em.kappa", -1.0),
    ("em.method", "soft"),
    ("em.init", "random"),
    ("em.data", "all"),
    ("em.tol", 0.0),
    ("em.max_iters", 0),
    ("surprise.p_floor", 0.0),
    ("surprise.p_floor", 0.01),
    ("surprise.v_floor", 1.0),
    ("surprise.test", "bonferroni"),
    ("surprise.detect_threshold", 0.2),
    ("surprise.min_rejections", 0),
    ("phase1.steps", 0),
    ("phase1.estimator", "bayes"),
    ("phase1.alpha_dep", 1.0),
    ("output.trace_seeds", -1),
    ("experiment.unknown_key", 3),
]


@pytest.mark.parametrize(("key", "value"), BAD)
def test_bad_value_names_its_key(key, value):
    with pytest.raises(ConfigError) as err:
        load_config(overrides={key: value})
    assert key.split(".")[0] in str(err.value)
    assert err.value.key.startswith(key.split("[")[0]) or key in str(err.value)


def test_defaults_follow_spec():
    cfg = load_config()
    assert isinstance(cfg, Config)
    assert cfg.experiment.n_seeds == 1024 and cfg.experiment.t_max == 100
    # SPEC §6 (revised): evidence accumulates and the stopping rule can be met
    assert cfg.experiment.max_epochs == 10 and cfg.experiment.epoch_tol == 0.05
    assert cfg.experiment.stop == "stable" and cfg.em.data == "cumulative" and cfg.em.hv_estimator == "map"
    assert cfg.surprise.alpha == 0.05 and cfg.surprise.test == "per_step"
    assert cfg.em.kappa == 1.0 and cfg.em.update_hv0 is False and cfg.em.init == "threshold"
    assert cfg.env.agent_side == 0.75 and cfg.env.spike_gap == 0.5
    assert detect_threshold(cfg.surprise) == pytest.approx(0.975)


CLI_BAD = [
    ("surprise.alpha=1.5", "surprise.alpha"),
    ("experiment.n_seeds=0", "experiment.n_seeds"),
    ("experiment.n_seeds=abc", "experiment.n_seeds"),  # a type error, caught by Hydra's schema
    ("experiment.bogus=1", "bogus"),  # unknown key, struct mode
    ("env.start=[20,7.5]", "env.start"),
    ("em.method=soft", "em.method"),
    ("agent.initial_ddn=file", "agent.cpt_file"),
]


@pytest.mark.parametrize(("override", "key"), CLI_BAD)
def test_cli_rejects_bad_value_before_compiling(tmp_path, override, key):
    """The CLI prints a message naming the key and exits non-zero, with no traceback, before any
    output is written (nothing compiles: the output directory is never created)."""
    proc = subprocess.run(
        [sys.executable, "-m", "acslwl_jax.cli", override, f"output.dir={tmp_path}/x"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode != 0
    assert key in proc.stderr + proc.stdout and "Traceback" not in proc.stderr
    assert not (tmp_path / "x").exists()
