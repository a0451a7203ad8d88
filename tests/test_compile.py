"""One compile per sweep over a numeric value: ``surprise.alpha`` is traced, so the jobs of a sweep over
it reuse the compiled phase 2 in-process.

XLA's backend compiles are counted with ``jax.monitoring`` (the duration event JAX records for every
backend compile), not timed. The first job may compile or load from the persistent cache; the test
asserts only that the later jobs obtain no new executable.
"""

from __future__ import annotations

import jax

import acslwl_jax as ax

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TINY = ["experiment.n_seeds=16", "experiment.t_max=12", "experiment.max_epochs=2", "em.max_iters=5",
        "experiment.control=none"]


def test_an_alpha_sweep_compiles_once_in_process():
    """Jobs 2-6 of a 6-job sweep over surprise.alpha compile nothing (job 1 compiled phase 2 for all of them)."""
    count = {"n": 0, "on": False}

    def listen(event, duration, **kwargs):  # noqa: ARG001
        if count["on"] and event == COMPILE_EVENT:
            count["n"] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    per_job = {}
    for alpha in (0.01, 0.02, 0.05, 0.1, 0.2, 0.3):
        count.update(n=0, on=True)
        try:
            result = ax.run(overrides=TINY + [f"surprise.alpha={alpha}"])
        finally:
            count["on"] = False
        per_job[alpha] = count["n"]
        assert len(result.seeds) == 16 * 2
    later = {a: n for a, n in per_job.items() if a != 0.01}
    assert all(n == 0 for n in later.values()), f"backend compiles per job: {per_job}"
