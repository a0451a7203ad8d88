"""Figures: a tiny real run writes readable PNGs; the drawing functions on hand-made tables."""

import inspect

import matplotlib
import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from PIL import Image

from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.output import plots
from acslwl_jax.output.tables import OBS, STEP_COLUMNS

TINY = {"experiment.n_seeds": 4, "experiment.t_max": 15, "experiment.max_epochs": 2,
        "em.max_iters": 3, "output.trace_seeds": 2, "output.progress": False,
        "output.figures": True}


def _check_png(path, min_side=200):
    assert path.is_file() and path.stat().st_size > 2000, path
    with Image.open(path) as im:
        im.verify()
    img = mpimg.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= min_side
    assert img[..., :3].std() > 0.01  # not a blank canvas


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from acslwl_jax import api

    out = tmp_path_factory.mktemp("fig") / "run"
    api.run(load_config(overrides=TINY)).save(out)
    return out


def test_a_tiny_run_writes_its_figures(tiny_run):
    figs = sorted(p.name for p in (tiny_run / "figures").glob("*.png"))
    assert figs == ["surprise_seed0_epoch0.png", "surprise_seed0_epoch1.png",
                    "trajectories_epoch0.png", "trajectories_epoch1.png"]
    for name in figs:
        _check_png(tiny_run / "figures" / name)
    assert (tiny_run / "DONE").is_file()
    assert not list((tiny_run / "figures").glob("*.tmp"))


def steps_frame(n_seeds=2, n_epochs=2, t_max=12):
    rng = np.random.default_rng(0)
    rows = []
    for s in range(n_seeds):
        for e in range(n_epochs):
            x, y = 1.0, 7.5
            for t in range(t_max):
                row = {c: 0 for c in STEP_COLUMNS}
                nx, ny = x + 0.6, y - 0.4 * (e + 1)
                row.update(seed=s, epoch=e, t=t, active=t < t_max - 2, x=x, y=y, x_next=nx,
                           y_next=ny, bumped=t % 4 == 3, reached=t == t_max - 3,
                           ip_hv=float(rng.uniform()), latent=t == 2)
                for v in OBS:
                    row[f"cs_{v}"] = float(rng.gamma(2.0))
                    row[f"reject_{v}"] = bool(t % 3 == 0)
                rows.append(row)
                x, y = nx, ny
    return pd.DataFrame(rows)[STEP_COLUMNS]


def test_run_figures_on_a_hand_made_table(tmp_path):
    cfg = load_config()
    written = plots.run_figures(tmp_path, pd.DataFrame(), steps_frame(n_epochs=3), params.arena(cfg),
                                params.detect_threshold(cfg))
    assert [p.name for p in written] == ["trajectories_epoch0.png", "surprise_seed0_epoch0.png",
                                         "trajectories_epoch2.png", "surprise_seed0_epoch2.png"]
    for p in written:
        _check_png(p)


def test_no_traced_seed_no_figure(tmp_path):
    assert plots.run_figures(tmp_path, pd.DataFrame(), pd.DataFrame(columns=STEP_COLUMNS),
                             params.arena(load_config())) == []
    assert not (tmp_path / "figures").exists()


def test_surprise_figure_marks_rejections_red_and_others_green():
    steps = steps_frame(n_seeds=1, n_epochs=1)
    fig = plots.surprise_figure(steps, seed=0, epoch=0, threshold=0.975)
    ax = fig.axes[0]
    accepted, rejected = ax.collections[0], ax.collections[1]
    active = steps[steps.active]
    n_rej = int(active.reject_D.sum())
    assert len(rejected.get_offsets()) == n_rej
    assert len(accepted.get_offsets()) == len(active) - n_rej
    red, green = matplotlib.colors.to_rgba("tab:red"), matplotlib.colors.to_rgba("tab:green")
    assert tuple(rejected.get_facecolor()[0]) == pytest.approx(red)
    assert tuple(accepted.get_facecolor()[0]) == pytest.approx(green)
    assert len(fig.axes) == len(OBS) + 1


def test_trajectory_figure_draws_every_spike():
    from acslwl_jax.model import env

    cfg = load_config()
    fig = plots.trajectory_figure(steps_frame(), params.arena(cfg), epoch=1)
    spikes, _ = env.spike_geometry(cfg.env.barrier_start, cfg.env.barrier_end,
                                   cfg.env.spike_gap, cfg.env.spike_length)
    fence = fig.axes[0].collections[0]
    assert len(fence.get_segments()) == len(spikes) == 28


def _agg(xs, rates, extra=None):
    rows = []
    for i, (x, r) in enumerate(zip(xs, rates, strict=True)):
        row = {"job": f"j{i}", "epoch": 0, "n": 100, "surprise.alpha": x, "rate_detected": r,
               "rate_detected_lo": max(0, r - 0.1), "rate_detected_hi": min(1, r + 0.1)}
        row.update(extra[i] if extra else {})
        rows.append(row)
    return pd.DataFrame(rows)


def test_aggregate_figure_numeric_and_grouped(tmp_path):
    df = _agg([0.01, 0.05, 0.01, 0.05], [0.2, 0.6, 0.3, 0.9],
              extra=[{"surprise.test": t} for t in ("per_step", "per_step", "pooled", "pooled")])
    fig = plots.aggregate_figure(df, "surprise.alpha", tmp_path / "a.png")
    _check_png(tmp_path / "a.png")
    ax = fig.axes[0]
    assert len(ax.containers) == 2  # one error-bar line per surprise.test
    data = ax.containers[1].lines[0]
    assert list(data.get_xdata()) == [0.01, 0.05] and list(data.get_ydata()) == [0.3, 0.9]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == \
        ["surprise.test=per_step", "surprise.test=pooled"]


def test_aggregate_figure_categories_missing_values_and_errors(tmp_path):
    df = _agg(["a", "b", "c"], [0.1, 0.5, 0.9])
    plots.aggregate_figure(df, "surprise.alpha", tmp_path / "c.png")
    _check_png(tmp_path / "c.png")
    df = _agg([0.5, np.nan, 0.9], [0.1, 0.5, 0.9])
    fig = plots.aggregate_figure(df, "surprise.alpha")
    assert "null not shown" in fig.axes[0].get_xlabel()
    with pytest.raises(KeyError, match="nope"):
        plots.aggregate_figure(df, "nope")
    with pytest.raises(ValueError, match="epoch 3"):
        plots.aggregate_figure(df, "surprise.alpha", epoch=3)


def test_plots_do_not_switch_the_global_backend():
    before = matplotlib.get_backend()
    plots.aggregate_figure(_agg([0.1, 0.2], [0.3, 0.4]), "surprise.alpha")
    assert matplotlib.get_backend() == before
    assert "import matplotlib.pyplot" not in inspect.getsource(plots)  # explicit Agg canvases
