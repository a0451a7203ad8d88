"""Calibrated detection (surprise.calibration=model_world, issue #15).

Under the agent's own model (the model world with no latent) the calibrated latent-event threshold
must give an epoch false-detection rate near alpha on keys the calibration never saw.
"""

import numpy as np
import pytest

from acslwl_jax import api
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import calibration


def test_upper_threshold_picks_the_atom_boundary_nearest_alpha():
    # 100 draws: 90 zeros, 7 at 2.0, 3 at 5.0. Sizes: c <= 2 -> 0.10, 2 < c <= 5 -> 0.03, above -> 0.
    v = np.array([0.0] * 90 + [2.0] * 7 + [5.0] * 3, np.float32)
    thr, size = calibration.upper_threshold(v, 0.05, floor=1.0)
    assert size == pytest.approx(0.03) and 2.0 < thr <= 5.0
    thr, size = calibration.upper_threshold(v, 0.09, floor=1.0)
    assert size == pytest.approx(0.10) and thr == pytest.approx(1.0)
    thr, size = calibration.upper_threshold(v, 0.05, floor=6.0)  # never below the floor
    assert thr == pytest.approx(6.0) and size == 0.0


def test_calibrated_epoch_false_detection_rate_is_near_alpha():
    """n = 1,024 fresh model-world epochs (experiment.seed = 7, t_max = 100), calibrated on 1,024
    others; the false-detection rate must lie in [alpha/2, 2 alpha] = [0.025, 0.10] (the binomial
    standard error at 0.05 is 0.007, so the band is > 3 SE wide on either side)."""
    alpha = 0.05
    cfg = load_config(overrides={
        "env.kind": "model_world", "world.effect": 0.0, "experiment.max_epochs": 1,
        "experiment.n_seeds": 1024, "experiment.seed": 7, "surprise.alpha": alpha,
        "surprise.calibration": "model_world", "surprise.calibration_seeds": 1024,
        "output.trace_seeds": 0,
    })
    run = api.run(cfg)  # the initial DDN and the calibration are chosen by the API
    calib = run.info["calibration"]
    rate = float(run.seeds[run.seeds.epoch == 0].detected.mean())
    assert alpha / 2 <= rate <= 2 * alpha, (rate, calib)
    assert alpha / 2 <= calib["epoch_size"] <= 2 * alpha
    assert calib["cu_critical"] >= 1.959  # never below SPEC's per-step threshold z_{0.975}
    # Without calibration the same rule is anti-conservative at the epoch level.
    plain = api.run(load_config(overrides={**{k: v for k, v in [
        ("env.kind", "model_world"), ("world.effect", 0.0), ("experiment.max_epochs", 1),
        ("experiment.n_seeds", 1024), ("experiment.seed", 7), ("output.trace_seeds", 0)]}}))
    assert float(plain.seeds[plain.seeds.epoch == 0].detected.mean()) >= rate
    assert plain.info["calibration"] is None


def test_calibration_refuses_per_seed_priors():
    with pytest.raises(ConfigError, match="surprise.calibration"):
        load_config(overrides={"surprise.calibration": "model_world", "agent.initial_ddn": "learned"})
