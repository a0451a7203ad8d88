"""The public API (acslwl_jax.run / RunResult / load_run / load_sweep) against the CLI, round trips,
the initial DDN choice, validation of a hand-built Config, and silence below the API."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import acslwl_jax as ax
from acslwl_jax import api, params
from acslwl_jax.engine import experiment
from acslwl_jax.model import ddn
from acslwl_jax.output import tables

# +sweep=tiny (4 seeds, 15 steps, 2 epochs) and a variant group: the CLI's group selections too.
OVERRIDES = ["+sweep=tiny", "+variant=clip", "experiment.seed=3", "experiment.n_seeds=5", "em.max_iters=4"]


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def api_run():
    return ax.run(overrides=OVERRIDES)


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "job"
    proc = _cli(*OVERRIDES, f"output.dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_api_and_cli_give_identical_tables(api_run, cli_dir):
    cli = ax.load_run(cli_dir)
    assert api_run.config.env.map_bounds == "clip" and api_run.config.experiment.n_seeds == 5
    pd.testing.assert_frame_equal(api_run.seeds, cli.seeds, check_exact=True)
    pd.testing.assert_frame_equal(api_run.steps, cli.steps, check_exact=True)
    assert api_run.summary == cli.summary
    assert set(api_run.cpts) == set(cli.cpts) == set(api.CPT_KEYS)
    for k in api.CPT_KEYS:
        np.testing.assert_array_equal(api_run.cpts[k], cli.cpts[k])
    # the resolved configurations agree except where the command line set output.dir
    assert dataclasses.replace(cli.config, output=dataclasses.replace(cli.config.output, dir=None)) == \
        api_run.config
    assert cli.info["overrides"] == [*OVERRIDES, f"output.dir={cli_dir}"]


def test_save_then_load_round_trips(api_run, tmp_path):
    out = api_run.save(tmp_path / "run")
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == sorted(
        ["seeds.parquet", "steps.parquet", "summary.json", "cpts.npz", "run.json", "DONE", "control.parquet"])
    back = ax.load_run(out)
    pd.testing.assert_frame_equal(back.control, api_run.control, check_exact=True)  # the no-fence control
    pd.testing.assert_frame_equal(back.seeds, api_run.seeds, check_exact=True)
    pd.testing.assert_frame_equal(back.steps, api_run.steps, check_exact=True)
    assert back.summary == api_run.summary and back.info == api_run.info and back.config == api_run.config
    for k in api.CPT_KEYS:
        np.testing.assert_array_equal(back.cpts[k], api_run.cpts[k])
    assert back.phase1 is None
    assert list(back.seeds.columns) == list(tables.SEED_COLUMNS)
    with pytest.raises(api.RunError, match="finished"):
        api_run.save(out)
    api_run.save(out, overwrite=True)  # replaced under the lock
    assert ax.load_run(out).seeds.equals(api_run.seeds)


def test_claims_and_named_cpt_axes(api_run):
    claims = api_run.claims
    assert list(claims.id) == list(range(8)) and set(claims.verdict) <= {"holds", "fails", "undetermined"}
    assert claims.verdict.tolist() == [c["verdict"] for c in api_run.summary["claims"]]
    for after, key in (("first", "claims_first"), ("last", "claims_last")):
        other = api_run.claims_at(after)
        assert other.verdict.tolist() == [c["verdict"] for c in api_run.summary[key]]
        assert set(other["after"]) == {after}
    with pytest.raises(ValueError, match="final, first, last"):
        api_run.claims_at("best")
    hv = api_run.cpt("hv")
    assert hv.dims == ("seed", "D", "HA", "BT", "TVF") and hv.shape == (5, 5, 11, 2, 2)
    np.testing.assert_array_equal(hv.seed, api_run.cpts["seed"])
    np.testing.assert_array_equal(hv.values, api_run.cpts["hv"])
    bt = api_run.cpt("cpt_BT")
    assert bt.dims == ("seed", "BT_next", "BT", "SF", "SA", "HV")
    np.testing.assert_allclose(bt.sum("BT_next"), 1.0, atol=1e-5)  # column-stochastic, by axis name
    assert api_run.cpt("structure").sel(variable="BT").dtype == bool
    with pytest.raises(KeyError, match="did you mean 'cpt_BT'"):
        api_run.cpt("cpt_bt")


def test_git_revision_is_read_before_the_run(monkeypatch):
    """run.json's git_revision names the checkout that started the run: a checkout changed while a
    long run goes on (its modules already imported) must not be recorded instead."""
    ran = []
    real = experiment.run_phase2
    monkeypatch.setattr(experiment, "run_phase2", lambda *a, **k: (ran.append(1), real(*a, **k))[1])
    monkeypatch.setattr(api, "_git_revision", lambda: "after" if ran else "before")
    result = ax.run(overrides=OVERRIDES)
    assert ran and result.info["git_revision"] == "before"


def test_git_dirty_says_whether_the_checkout_had_uncommitted_changes(tmp_path):
    """run.json's git_dirty: a revision alone does not name the code when tracked files were edited."""
    import subprocess

    git = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    (tmp_path / "f.py").write_text("x = 1\n")
    git("add", "f.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    assert api._git_dirty(tmp_path) is False
    (tmp_path / "new.py").write_text("untracked\n")  # untracked files are not the package's code
    assert api._git_dirty(tmp_path) is False
    (tmp_path / "f.py").write_text("x = 2\n")
    assert api._git_dirty(tmp_path) is True
    assert api._git_dirty(tmp_path.parent / "no-such-dir") is None


def test_a_hand_built_invalid_config_gets_the_cli_error():
    cfg = ax.load_config()
    bad = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment, n_seeds=-5))
    with pytest.raises(ax.ConfigError) as err:
        ax.run(bad)
    proc = _cli("experiment.n_seeds=-5", timeout=120)
    assert proc.returncode == 2
    line = proc.stderr.strip()
    assert "\n" not in line and "Traceback" not in proc.stderr
    assert line == f"acslwl-run: error: {err.value}"
    assert "experiment.n_seeds" in line and ">= 1" in line


def test_wrong_types_get_the_clis_one_line_error():
    """Issue 22, item 7: run(config={"experiment": {"seed": True}}) was accepted and ran (a bool is an
    int in Python); now the API and the CLI reject it with the same line, before anything compiles."""
    with pytest.raises(ax.ConfigError) as err:
        ax.run(config={"experiment": {"seed": True}})
    assert str(err.value) == "invalid config value experiment.seed=True: must be an integer (got bool)"
    proc = _cli("experiment.seed=true", timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip() == f"acslwl-run: error: {err.value}"
    for config, key in (({"experiment": {"n_seeds": False}}, "experiment.n_seeds"),
                        ({"experiment": {"n_seeds": 4.0}}, "experiment.n_seeds"),
                        ({"surprise": {"alpha": True}}, "surprise.alpha"),
                        ({"surprise": {"alpha": "0.05"}}, "surprise.alpha"),
                        ({"output": {"figures": "yes"}}, "output.figures"),
                        ({"env": {"target": [10.0, True]}}, "env.target[1]"),
                        ({"world": {"parents": "BT"}}, "world.parents"),
                        ({"agent": {"cpt_file": 3}}, "agent.cpt_file")):
        with pytest.raises(ax.ConfigError) as err:
            api.resolve(config)
        assert err.value.key == key and "\n" not in str(err.value)
    assert api.resolve({"surprise": {"alpha": 0.1}, "env": {"target": (9, 7.5)}}).env.target == [9.0, 7.5]


def test_bad_override_and_unknown_group_are_config_errors():
    with pytest.raises(ax.ConfigError, match="surprise.alpha"):
        ax.run(overrides=["+sweep=tiny", "surprise.alpha=2"])
    with pytest.raises(ax.ConfigError, match="overrides"):
        ax.run(overrides=["+variant=no_such_variant"])


def test_nothing_below_the_api_prints(capsys, monkeypatch):
    ax.run(overrides=["+sweep=tiny", "experiment.n_seeds=2", "experiment.max_epochs=1"])
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    # progress=True: what acslwl-run shows, on stderr only (lines: stderr is not a terminal here)
    monkeypatch.delenv("ACSLWL_PROGRESS", raising=False)
    ax.run(overrides=["+sweep=tiny", "experiment.n_seeds=2", "experiment.max_epochs=1"], progress=True)
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "phase 2: 2 seeds x up to 1 epochs" in captured.err and "compiles" in captured.err
    assert "phase 2: done, 2 seed-epochs in" in captured.err and "seed-epochs/s" in captured.err
    assert "None" not in captured.err


# ----------------------------------------------------------------------------------- initial DDN

SMALL = ["+sweep=tiny", "experiment.n_seeds=3", "experiment.max_epochs=2"]


def _prior_file(path, p: float) -> str:
    prior = ddn.paper_prior(p)
    np.savez(path, **{f"cpt_{n}": np.asarray(t[..., 0]) for n, t in
                      zip(("D", "HA", "BT", "TVF"), prior.cpts, strict=True)})
    return str(path)


def test_initial_ddn_file_is_used(tmp_path):
    """A file holding the appendix CPTs with p = 0.6 runs exactly like initial_ddn=paper with
    agent.p=0.6, and differently from the default p = 0.2 (the file is not ignored)."""
    path = _prior_file(tmp_path / "p06.npz", 0.6)
    from_file = ax.run(overrides=[*SMALL, "agent.initial_ddn=file", f"agent.cpt_file={path}"])
    paper06 = ax.run(overrides=[*SMALL, "agent.p=0.6"])
    paper02 = ax.run(overrides=SMALL)
    pd.testing.assert_frame_equal(from_file.seeds, paper06.seeds, check_exact=True)
    assert not np.array_equal(from_file.cpts["cpt_HA"], paper02.cpts["cpt_HA"])
    with pytest.raises(ax.ConfigError, match="agent.cpt_file"):
        ax.run(overrides=[*SMALL, "agent.initial_ddn=file", f"agent.cpt_file={tmp_path / 'missing.npz'}"])


class StageRecorder:
    """A progress object with stages (as acslwl_jax.progress.Progress): records every event."""

    def __init__(self):
        self.events = []

    def stage(self, name, total, unit, start=None):
        self.events.append((name, "start", total, unit))
        return lambda done, total_units, text: self.events.append((name, done, total_units, text))

    def line(self, text):
        self.events.append(("line", text))


def test_initial_ddn_paper_and_learned(tmp_path):
    rec = StageRecorder()
    learned = ax.run(overrides=[*SMALL, "agent.initial_ddn=learned", "phase1.steps=500"], progress=rec)
    stages = [e for e in rec.events if e[1] == "start"]
    assert stages == [("phase 1", "start", 3, "seed"), ("phase 2", "start", 3 * 2, "seed-epoch")]
    p1 = [e for e in rec.events if e[0] == "phase 1" and e[1] not in ("start", None)]
    assert p1 and p1[-1][1:3] == (3, 3)  # a phase-1 bar: seeds done of seeds
    assert rec.events[-1] == ("phase 2", None, None, None)  # each stage is closed
    assert learned.phase1 is not None and set(learned.phase1.edges.seed) == set(range(3))
    assert learned.phase1.report["n_seeds"] == 3 and learned.info["phase1"] == learned.phase1.report
    cfg = learned.config
    priors = api.run_phase1(cfg).priors
    direct = experiment.run_phase2(*params.phase2_inputs(cfg), priors_per_seed=priors)
    pd.testing.assert_frame_equal(learned.seeds, tables.seeds_table(direct), check_exact=True)
    paper = ax.run(overrides=SMALL)
    direct = experiment.run_phase2(*params.phase2_inputs(paper.config), prior=ddn.paper_prior(0.2))
    pd.testing.assert_frame_equal(paper.seeds, tables.seeds_table(direct), check_exact=True)
    # the learned run's files, phase 1 included, round-trip too
    back = ax.load_run(learned.save(tmp_path / "learned"))
    pd.testing.assert_frame_equal(back.phase1.edges, learned.phase1.edges, check_exact=True)
    assert back.phase1.report == learned.phase1.report


def test_run_phase2_needs_an_explicit_initial_ddn():
    cfg = ax.load_config(overrides={"experiment.n_seeds": 2})
    with pytest.raises(ValueError, match="exactly one"):
        experiment.run_phase2(*params.phase2_inputs(cfg))


# ----------------------------------------------------------------------------------- phase 1 world


def test_phase1_honours_map_bounds():
    import jax

    from acslwl_jax.model import discovery

    skip = params.phase1_static(ax.load_config())
    clip = params.phase1_static(ax.load_config(overrides={"env.map_bounds": "clip", "env.barrier": True}))
    assert float(skip.env_params().bounds_clip) == 0.0 and float(clip.env_params().bounds_clip) == 1.0
    assert float(clip.env_params().barrier) == 0.0  # phase 1 is barrier-free whatever env.barrier says
    key = discovery.phase1_keys(0, 0, 1)[0]
    a = discovery.collect(key, skip.env_params(), 3000, 100)
    b = discovery.collect(key, clip.env_params(), 3000, 100)
    # same actions (same key), different observations: the wall stops a move instead of skipping it
    np.testing.assert_array_equal(np.asarray(a.action), np.asarray(b.action))
    assert not np.array_equal(np.asarray(a.x_next), np.asarray(b.x_next))
    del jax


# ----------------------------------------------------------------------------------- sweeps


def test_load_sweep_has_every_job_with_its_resolved_config(tmp_path):
    root = tmp_path / "sweep"
    for alpha in (0.05, 0.2):
        ax.run(overrides=[*SMALL, f"surprise.alpha={alpha}"]).save(root / f"surprise.alpha={alpha}")
    (root / "unfinished").mkdir()
    (root / "unfinished" / "run.json").write_text(json.dumps({}))
    df = ax.load_sweep(root)
    assert len(df) == 2 * 3 * 2 and df.job.nunique() == 2
    assert set(df["surprise.alpha"]) == {0.05, 0.2}
    assert (df["experiment.n_seeds"] == 3).all() and (df["env.map_bounds"] == "skip").all()
    assert df["env.target"].iloc[0] == (10.0, 7.5)
    assert list(df.columns[1:1 + len(tables.SEED_COLUMNS)]) == list(tables.SEED_COLUMNS)
    assert df.attrs["unfinished"] == ["unfinished"]
    agg = ax.aggregate_sweep(root)
    assert len(agg) == 2 * 2 and set(agg.job) == set(df.job)


def test_public_names_are_re_exported_by_name():
    import acslwl_jax
    from acslwl_jax import api, config
    from acslwl_jax.output import claims, recovery

    assert acslwl_jax.run is api.run and acslwl_jax.RunResult is api.RunResult
    assert acslwl_jax.load_config is config.load_config and acslwl_jax.claims is claims
    assert acslwl_jax.recovery is recovery
    assert set(acslwl_jax.__all__) >= {"run", "RunResult", "load_run", "load_sweep", "aggregate_sweep",
                                       "load_config", "Config", "claims", "recovery"}
    with pytest.raises(AttributeError):
        acslwl_jax.no_such_name  # noqa: B018
