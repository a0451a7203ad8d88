"""Progress people understand: stage lines, status events as lines, the unit seed-epochs/s, a line
per job of a sweep with its ETA (acslwl_jax/progress.py, acslwl_jax/callbacks.py)."""

import io

from acslwl_jax.callbacks import sweep_line
from acslwl_jax.progress import Progress


def test_lines_mode_shows_the_stage_the_compile_event_the_rate_and_the_end():
    out = io.StringIO()
    p = Progress(mode="lines", prefix="job 2/4: ", stream=out)
    update = p.stage("phase 2", 1000, "seed-epoch", start="phase 2: 100 seeds x up to 10 epochs")
    update(0, 10, "compiling the epoch function")  # the engine's status event (issue 23)
    update(0, 10, "compiling the epoch function")  # shown once
    for done in range(1, 11):
        update(done, 10, f"seeds 0-99 epoch {done}/10")
    update(None, None, None)
    lines = out.getvalue().splitlines()
    assert lines[0] == "job 2/4: phase 2: 100 seeds x up to 10 epochs"
    assert lines[1] == "job 2/4: phase 2: compiling the epoch function"
    assert sum("compiling" in ln for ln in lines) == 1
    ticks = [ln for ln in lines if "%" in ln]
    assert len(ticks) == 10 and "(100/1,000 seed-epochs; the first call, compile included, took" in ticks[0]
    assert "epoch 1/10" in ticks[0] and "ETA" not in ticks[0]  # no rate from the compiling call
    assert "(200/1,000 seed-epochs, " in ticks[1] and "seed-epochs/s, ETA" in ticks[1]
    assert lines[-1].startswith("job 2/4: phase 2: done, 1,000 seed-epochs in ")


def test_off_prints_nothing_and_bar_mode_writes_a_bar():
    out = io.StringIO()
    update = Progress(mode="off", stream=out).stage("phase 1", 8, "seed")
    update(8, 8, "seeds 0-7")
    update(None, None, None)
    assert out.getvalue() == ""
    out = io.StringIO()
    p = Progress(mode="bar", stream=out)
    update = p.stage("phase 1", 8, "seed")
    update(4, 8, "seeds 0-3")
    update(8, 8, "seeds 4-7")
    update(None, None, None)
    text = out.getvalue()
    assert "phase 1: 8 seeds" in text and "seed/s" in text and "phase 1: done, 8 seeds in" in text


def test_sweep_line_has_job_k_of_n_and_an_eta():
    assert sweep_line(1, 6, "surprise.alpha=0.01", 0, 0, 0.0) == \
        "acslwl-run: job 1 of 6 (surprise.alpha=0.01): 0 finished, elapsed 0 min 00 s"
    # 2 jobs finished in 60 s -> 30 s per job; 4 left -> 2 min
    assert sweep_line(3, 6, "a=1", 2, 2, 60.0).endswith("2 finished, elapsed 1 min 00 s, ETA 2 min 00 s")
    assert sweep_line(3, None, "", 2, 2, 60.0) == "acslwl-run: job 3: 2 finished, elapsed 1 min 00 s"
