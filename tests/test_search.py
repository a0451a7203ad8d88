"""The design-space search (+sweep=detour_search, issue #15): objective, composition, a tiny study.

The tiny study runs 2 Optuna trials end to end through ``acslwl-run -m``, then resumes the same
study from its sqlite storage (in the sweep directory) for one more trial.
"""

import os
import pathlib
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

import acslwl_jax.cli  # noqa: F401  (registers the config schema and the acslwl_digest resolver)
from acslwl_jax.config import load_config
from acslwl_jax.output import objective

CONF = pathlib.Path(__file__).resolve().parents[1] / "acslwl_jax" / "conf"


def _claims(verdicts, lo=0.6, hi=0.7):
    return [{"id": i, "verdict": v, "statistic": 0.0, "lo": lo, "hi": hi, "n": 10}
            for i, v in enumerate(verdicts)]


def test_objective_counts_holding_claims_first_then_margins():
    five = _claims(["holds"] * 5 + ["fails"] * 3)
    four = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.99, hi=-5.0)  # better margins, fewer holds
    assert 5 <= objective.objective(five) < 6 and 4 <= objective.objective(four) < 5
    assert objective.objective(five) > objective.objective(four)
    near = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.49, hi=0.51)
    far = _claims(["holds"] * 4 + ["fails"] * 4, lo=0.01, hi=0.99)
    assert objective.objective(near) > objective.objective(far)  # the tie-break


def test_claim_margins_follow_each_verdict_rule():
    assert objective.claim_margin({"id": 0, "verdict": "holds", "lo": 0.0, "hi": 0.1}) == pytest.approx(0.8)
    assert objective.claim_margin({"id": 2, "verdict": "fails", "lo": 0.3, "hi": 0.4}) == pytest.approx(-0.4)
    assert objective.claim_margin({"id": 6, "verdict": "holds", "lo": -9.0, "hi": -2.0}) > 0.9
    assert objective.claim_margin({"id": 5, "verdict": "undetermined", "lo": None, "hi": None}) == -1.0
    assert objective.objective([]) == pytest.approx(0.0)


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=True)


def test_study_composes_with_seeded_tpe_and_storage_in_the_sweep_dir():
    cfg = _compose(["+sweep=detour_search"])
    sweeper = cfg.hydra.sweeper
    assert "optuna" in sweeper._target_.lower()
    assert sweeper.sampler._target_ == "optuna.samplers.TPESampler" and sweeper.sampler.seed is not None
    assert sweeper.direction == "maximize" and sweeper.n_trials == 24
    assert sweeper.storage == f"sqlite:///{cfg.hydra.sweep.dir}/study.db"
    assert cfg.experiment.n_seeds >= 512
    for key in ("agent.p", "agent.l_right", "agent.c_aside", "utility.heading", "utility.energy_scale",
                "surprise.test", "surprise.alpha", "surprise.calibration", "em.data", "em.kappa"):
        assert key in sweeper.params, key
    tiny = _compose(["+sweep=[detour_search,tiny]"])
    assert tiny.hydra.sweeper.n_trials == 3 and tiny.experiment.n_seeds < 16
    from omegaconf import OmegaConf

    data = OmegaConf.to_container(tiny, resolve=False)
    data.pop("hydra", None)
    load_config(data)  # the composed job config is valid


def _env():
    env = dict(os.environ)
    cache = env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def _study(tmp_path, n_trials):
    args = [sys.executable, "-m", "acslwl_jax.cli", "-m", "+sweep=[detour_search,tiny]",
            f"search.n_trials={n_trials}", f"hydra.sweep.dir={tmp_path / 'study'}",
            "hydra.callbacks.sweep.figures=false", "experiment.t_max=10"]
    proc = subprocess.run(args, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_tiny_study_runs_trials_end_to_end_and_resumes_from_its_storage(tmp_path):
    optuna = pytest.importorskip("optuna")
    _study(tmp_path, 2)
    db = tmp_path / "study" / "study.db"
    assert db.exists()
    storage = f"sqlite:///{db}"
    study = optuna.load_study(study_name="detour_search", storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2
    for t in done:  # each value is the objective of the trial's own summary.json
        assert 0.0 <= t.value < 9.0
    values = sorted(t.value for t in done)
    runs = sorted(p.parent for p in (tmp_path / "study").glob("*/summary.json"))
    assert sorted(objective.run_value(r) for r in runs) == pytest.approx(values)
    first_params = [t.params for t in done]
    _study(tmp_path, 1)  # the same command again: the same study, one more trial
    study = optuna.load_study(study_name="detour_search", storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 3 and [t.params for t in done[:2]] == first_params
