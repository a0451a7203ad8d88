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
from acslwl_jax.output.tables import OBS, SEED_COLUMNS, STEP_COLUMNS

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
    assert figs == ["claims.png", "learning_curve.png", "surprise_seed0_epoch0.png", "surprise_seed0_epoch1.png",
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


def test_learning_curve_figure_from_the_summary(tmp_path):
    """run_figures draws figures/learning_curve.png from summary["learning_curve"]
    (claims.learning_curve): the curve's means, its seeds still learning and improved_share in the title."""
    from acslwl_jax.output import claims

    bumps = np.array([[10, 5, 6, 4], [12, 13, 14, 15], [8, 2, 2, 2]])
    n, e = bumps.shape
    seeds = pd.DataFrame({"seed": np.repeat(np.arange(n), e), "epoch": np.tile(np.arange(e), n),
                          "bumps": bumps.ravel(), "reached": (bumps < 5).ravel(),
                          "stop_epoch": np.repeat([-1, -1, 1], e)})
    summary = {"learning_curve": claims.learning_curve(seeds)}
    written = plots.run_figures(tmp_path, seeds, pd.DataFrame(columns=STEP_COLUMNS), summary=summary)
    assert [p.name for p in written] == ["learning_curve.png"]
    _check_png(written[0])
    table = plots.learning_curve(summary)
    np.testing.assert_allclose(table.bumps_mean, bumps.mean(axis=0))
    assert list(table.n_active) == [3, 3, 2, 2]  # the third seed converged at the end of epoch 1
    fig = plots.learning_curve_figure(table, title=plots.learning_curve_title(summary, table))
    assert "epochs 1-3" in fig._suptitle.get_text() and "66.7 %" in fig._suptitle.get_text()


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


# ----------------------------------------------------------------------------------- what matters


def _seeds(n=20, n_epochs=3):
    rows = []
    for s in range(n):
        for e in range(n_epochs):
            row = {c: 0 for c in SEED_COLUMNS}
            row.update(seed=s, epoch=e, epoch_active=e < 2 or s < 5, bumps=10 - 3 * e + s % 2, reached=s < 4 * e,
                       n_impossible_D=e + 1, n_impossible_BT=0)
            rows.append(row)
    return pd.DataFrame(rows)


def test_learning_curve_from_the_seeds_table_and_from_the_summary():
    seeds = _seeds()
    curve = plots.learning_curve(None, seeds)
    assert list(curve.epoch) == [0, 1, 2] and list(curve.n_active) == [20, 20, 5]
    np.testing.assert_allclose(curve.bumps_mean, [10.5, 7.5, 4.5])
    assert (curve.bumps_lo < curve.bumps_mean).all() and (curve.bumps_hi > curve.bumps_mean).all()
    np.testing.assert_allclose(curve.reached_rate, [0.0, 0.2, 0.4])
    # summary["learning_curve"] (issue 20's key) wins when the summary has it
    given = {"learning_curve": [{"epoch": e, "n": 20, "n_active": 7, "bumps": {"mean": 1.0 + e, "lo": 0.5, "hi": 9.0},
                                 "reached": {"rate": 0.5, "lo": 0.3, "hi": 0.7}} for e in range(2)]}
    from_summary = plots.learning_curve(given, seeds)
    assert list(from_summary.bumps_mean) == [1.0, 2.0] and list(from_summary.n_active) == [7, 7]
    # an unknown layout falls back to the seeds table
    assert len(plots.learning_curve({"learning_curve": {"x": 1}}, seeds)) == 3
    fig = plots.learning_curve_figure(curve)
    line = fig.axes[0].containers[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), [10.5, 7.5, 4.5])
    with pytest.raises(ValueError, match="no learning curve"):
        plots.learning_curve(None, None)


def test_claims_panel_colours_each_claim_by_its_verdict(tmp_path):
    claims = [{"id": i, "name": f"c{i}", "verdict": v, "statistic": s, "lo": lo, "hi": hi, "n": 10,
               "measure": m} for i, (v, s, lo, hi, m) in enumerate([
                   ("holds", 0.9, 0.8, 0.95, "share (Wilson 95 %)"), ("fails", -1.0, -2.0, 0.5, "mean difference"),
                   ("undetermined", None, None, None, "no seed")])]
    fig = plots.claims_figure(claims, tmp_path / "claims.png")
    _check_png(tmp_path / "claims.png", min_side=150)
    assert len(fig.axes) == 3
    for ax, verdict in zip(fig.axes[:2], ("holds", "fails"), strict=True):
        colour = ax.containers[0].lines[0].get_color()
        assert matplotlib.colors.to_rgba(colour) == matplotlib.colors.to_rgba(plots.VERDICT_COLOURS[verdict])
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert any(t.startswith("undetermined (n=10)") for t in texts)
    # each panel marks its own claim's threshold (SPEC §7): claim 0 at 0.10, claim 1 at 0.5
    from acslwl_jax.output.claims import THRESHOLDS

    for ax, cid in zip(fig.axes[:2], (0, 1), strict=True):
        assert [ln.get_xdata()[0] for ln in ax.lines if ln.get_linestyle() == ":"] == [THRESHOLDS[cid]]


def test_surprise_figure_marks_floor_dependent_values():
    steps = steps_frame(n_seeds=1, n_epochs=1)
    counts = plots.impossible_counts(_seeds(), 0, 0)
    assert counts == {"D": 1, "HA": 0, "BT": 0, "TVF": 0}
    fig = plots.surprise_figure(steps, seed=0, epoch=0, impossible=counts)
    notes = [t.get_text() for t in fig.axes[0].texts]
    assert any(plots.FLOOR_NOTE in t and "1 step(s)" in t for t in notes)
    assert not any(plots.FLOOR_NOTE in t.get_text() for t in fig.axes[2].texts)  # BT: none


def test_sweep_figures_related_sets_claims_and_curves(tmp_path):
    rows = []
    for i, (alpha, verdict) in enumerate(((0.01, "holds"), (0.1, "fails"))):
        for e in range(2):
            rows.append({"job": f"j{i}", "epoch": e, "n": 100, "surprise.alpha": alpha,
                         "rate_related_D+BT": 0.2 + 0.5 * i, "rate_related_D+BT_lo": 0.1, "rate_related_D+BT_hi": 0.9,
                         "rate_related_BT": 0.7 - 0.5 * i, "rate_related_BT_lo": 0.1, "rate_related_BT_hi": 0.9,
                         "rate_detected": 1.0, "rate_detected_lo": 0.96, "rate_detected_hi": 1.0,
                         "bumps_mean": 10.0 - e, "bumps_sem": 0.5, "rate_reached": 0.1 * e,
                         "rate_reached_lo": 0.0, "rate_reached_hi": 0.3, "claim1_verdict": verdict,
                         "claim1_stat": 0.9 - 0.5 * i})
    df = pd.DataFrame(rows)
    written = plots.sweep_figures(df, tmp_path)
    assert sorted(p.name for p in written) == ["claims.png", "detection_rate_vs_surprise.alpha.png",
                                               "learning_curves.png", "related_sets_vs_surprise.alpha.png"]
    for p in written:
        _check_png(p, min_side=150)
    fig = plots.related_sets_figure(df, "surprise.alpha")
    assert sorted(ax.get_title() for ax in fig.axes) == ["related set = BT", "related set = D+BT"]
    d_bt = next(ax for ax in fig.axes if ax.get_title().endswith("D+BT"))
    np.testing.assert_allclose(d_bt.containers[0].lines[0].get_ydata(), [0.2, 0.7])
    grid = plots.claims_sweep_figure(df)
    assert [t.get_text() for t in grid.axes[0].texts] == ["0.9", "0.4"]
    curves = plots.learning_curves_figure(df)
    assert len(curves.axes[0].containers) == 2
