"""Cost of the learning and planning levers (issue 25) per fit, as ratios to the paper's in the same run.

Three measurements, one process:

1. **Policy table** (``agent.horizon``): ``planning.policy_of`` vmapped over ``--seeds`` models with
   an active hidden variable (the fits of step 2's data, tiled), for H = 1 (the paper's MEU table,
   ``ddn.policy_of``) and each H of ``--horizons`` (gamma 0.9); median of ``--reps`` calls after a
   warm-up; per-fit time and the ratio to H = 1.
2. **EM fit** (``em.tying``): ``em.fit`` (hard EM, the engine's settings: ``track_objective=False``,
   kappa 1, tol 1e-6, max_iters 100) vmapped over ``--fit-seeds`` seeds of real data: the cumulative
   EM buffers (every epoch's transitions) of the first seeds of a default run with ``em.tying=shared``
   (10 epochs of 100 steps, ``--data-seeds`` seeds), each with the run's final related set; per-fit
   time for none / shared / hierarchical and the ratio to none; also the compile time of each.
3. **Convergence of the shared fit on those data** (``em.tie_steps``): for each seed, the HV = 1 counts
   of its final ``shared`` fit, then ``em_tying.fit_shared`` with ``tie_steps`` in ``--tie-steps``:
   the gradient norm of the scaled objective at the end (median and max over seeds) and the largest
   difference of the HV = 1 columns from a float64 SciPy L-BFGS-B fit of the same objective
   (gtol 1e-10).

    python benchmarks/learning.py                    # about 10 min on 2 loaded cores
    python benchmarks/learning.py --seeds 64 --fit-seeds 32 --data-seeds 32 --reps 1   # quick

Prints a table and one JSON document (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np

import acslwl_jax  # noqa: F401  (the AVX pin before JAX starts)


def _timed(fn, *args, reps: int):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def real_data(n_seeds: int, seed: int = 0, tying: str = "shared"):
    """The cumulative EM buffers and final related sets of the first seeds of a default run with
    ``em.tying=tying`` (all seeds traced; ``benchmarks/em_fit.py`` takes the default, ``none``)."""
    import jax.numpy as jnp

    from acslwl_jax import params
    from acslwl_jax.config import load_config
    from acslwl_jax.engine import experiment
    from acslwl_jax.model import em

    cfg = load_config(overrides={"experiment.n_seeds": n_seeds, "output.trace_seeds": n_seeds,
                                 "experiment.seed": seed, "em.tying": tying, "experiment.control": "none"})
    static, phase, spec = params.phase2_inputs(cfg)
    res = experiment.run_phase2(static, phase, spec, prior=params.paper_prior(cfg))
    tr = res.traces  # [n, epochs, t_max, ...]
    n, e, t = tr.active.shape
    first = np.zeros((n, e, t), bool)
    first[:, :, 0] = True
    flat = lambda a: jnp.asarray(a.reshape((n, e * t) + a.shape[3:]))  # noqa: E731
    data = em.Transitions(flat(tr.x), flat(tr.x_next), flat(tr.action), flat(tr.ip_hv), flat(tr.utility),
                          flat(tr.active), flat(first))
    return data, jnp.asarray(res.final.related), jnp.asarray(res.final.hv_on)


def scipy_shared(p0s, n1s, l2):
    """float64 SciPy L-BFGS-B maximiser of em_tying.shared_objective (its closed-form gradient)."""
    import scipy.optimize

    p0s = [np.asarray(p, np.float64) for p in p0s]
    n1s = [np.where(p > 0, np.asarray(n, np.float64), 0.0) for p, n in zip(p0s, n1s, strict=True)]
    shapes = [p.shape[:2] for p in p0s]
    cuts = np.cumsum([0] + [a * b for a, b in shapes])

    def neg(v):
        total, grads = 0.0, []
        for i, (p, n) in enumerate(zip(p0s, n1s, strict=True)):
            th = v[cuts[i]:cuts[i + 1]].reshape(shapes[i])
            e = p * np.exp(th - th.max(axis=0, keepdims=True))[:, :, None, None]
            z = e.sum(axis=0)
            p1 = e / z
            col = n.sum(axis=0)
            log_z = np.log(z) + th.max(axis=0)[:, None, None]
            total += (n * th[:, :, None, None]).sum() - (col * log_z).sum() - 0.5 * l2 * (th * th).sum()
            grads.append((n.sum(axis=(2, 3)) - (col[None] * p1).sum(axis=(2, 3)) - l2 * th).ravel())
        return -total, -np.concatenate(grads)

    res = scipy.optimize.minimize(neg, np.zeros(cuts[-1]), jac=True, method="L-BFGS-B",
                                  options=dict(gtol=1e-10, ftol=1e-15, maxiter=20000))
    return [res.x[cuts[i]:cuts[i + 1]].reshape(s) for i, s in enumerate(shapes)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=256, help="models per policy-table call")
    p.add_argument("--fit-seeds", type=int, default=64, help="seeds per vmapped EM call")
    p.add_argument("--data-seeds", type=int, default=64, help="seeds of the run that gives the EM data")
    p.add_argument("--horizons", default="2,5,10")
    p.add_argument("--tie-steps", default="5,10,20,30,50")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", default=None)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp

    from acslwl_jax.model import ddn, em, em_tying, planning
    from acslwl_jax.model import utility as u

    out = {"schema": "acslwl-learning-bench/1", "machine": {
        "platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
        "backend": jax.default_backend(), "loadavg_start": os.getloadavg()}, "settings": vars(args)}
    t_all = time.perf_counter()
    prior = ddn.paper_prior()
    data, related, hv_on = real_data(args.data_seeds)
    keep = np.flatnonzero(np.asarray(hv_on))
    take = np.resize(keep, args.fit_seeds)  # seeds whose run added the HV, tiled to --fit-seeds
    data_f = jax.tree.map(lambda a: a[take], data)
    mask_f = related[take]
    ps = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6), jnp.asarray(1.0), jnp.asarray(1.0))
    keys = jax.random.split(jax.random.PRNGKey(0), args.fit_seeds)

    # 2. EM fit per tying
    fits, em_rows = {}, {}
    for tying in em_tying.TYINGS:
        fn = jax.jit(jax.vmap(lambda k, d, m, tying=tying: em.fit(k, prior, d, m, m, ps, track_objective=False,
                                                                 tying=tying)))
        first, med = _timed(fn, keys, data_f, mask_f, reps=args.reps)
        fits[tying] = fn(keys, data_f, mask_f)
        em_rows[tying] = {"first_call_s": round(first, 3), "median_s": med,
                          "per_fit_ms": 1e3 * med / args.fit_seeds,
                          "iterations_mean": float(np.mean(np.asarray(fits[tying][1].iterations))),
                          "iterations_max": int(np.max(np.asarray(fits[tying][1].iterations)))}
    for row in em_rows.values():
        row["ratio_vs_none"] = row["median_s"] / em_rows["none"]["median_s"]
    out["em_fit"] = em_rows

    # 1. Policy table per horizon, over the fitted models (HV active), tiled to --seeds
    models = jax.tree.map(lambda a: a[np.resize(np.arange(args.fit_seeds), args.seeds)], fits["shared"][0])
    pol_rows = {}
    for h in [1] + [int(v) for v in args.horizons.split(",") if v]:
        fn = jax.jit(jax.vmap(lambda m, h=h: planning.policy_of(m, u.PAPER_UTILITY, h, 0.9)))
        first, med = _timed(fn, models, reps=args.reps)
        pol_rows[h] = {"first_call_s": round(first, 3), "median_s": med, "per_fit_us": 1e6 * med / args.seeds}
    for row in pol_rows.values():
        row["ratio_vs_h1"] = row["median_s"] / pol_rows[1]["median_s"]
    out["policy_table"] = pol_rows

    # 3. Convergence of the shared fit on the final imputations' counts
    model_s, res_s = fits["shared"]
    weights = jax.vmap(em.transition_weights)(data_f.utility, data_f.valid, data_f.first)
    counts = jax.vmap(em.sufficient_counts)(data_f, weights, res_s.hv_assign)
    p0s = tuple(t[..., 0] for t in prior.cpts)
    n1s = tuple(jnp.where(mask_f[:, c, None, None, None, None], counts.child[c][..., 1], 0.0) for c in range(4))
    n_ref = min(args.fit_seeds, 16)
    ref_cols = []
    for i in range(n_ref):
        th = scipy_shared(p0s, [np.asarray(n[i]) for n in n1s], 1.0)
        ref_cols.append(em_tying.shared_columns(tuple(np.asarray(p, np.float64) for p in p0s), th))
    conv = {}
    for steps in [int(v) for v in args.tie_steps.split(",") if v]:
        fn = jax.jit(jax.vmap(lambda n, steps=steps: em_tying.fit_shared(p0s, n, 1.0, 1.0, steps)))
        fit = fn(n1s)
        cols = jax.vmap(lambda th: em_tying.shared_columns(p0s, th))(fit.theta)
        gaps = [max(float(np.max(np.abs(np.asarray(cols[c][i]) - np.asarray(ref_cols[i][c])))) for c in range(4))
                for i in range(n_ref)]
        g = np.asarray(fit.grad_norm)
        conv[steps] = {"grad_norm_median": float(np.median(g)), "grad_norm_max": float(np.max(g)),
                       "max_column_gap_vs_scipy": max(gaps)}
    out["shared_convergence"] = conv
    out["machine"]["loadavg_end"] = os.getloadavg()
    out["wall_s"] = time.perf_counter() - t_all

    print(f"EM fit per tying ({args.fit_seeds} seeds of real data, {data_f.x.shape[1]} transitions each):")
    for k, r in em_rows.items():
        print(f"  {k:13s} {r['per_fit_ms']:8.2f} ms/fit  x{r['ratio_vs_none']:.2f}  "
              f"iterations mean {r['iterations_mean']:.1f}  first call {r['first_call_s']:.1f} s")
    print(f"policy table per horizon ({args.seeds} models):")
    for k, r in pol_rows.items():
        print(f"  H={k:<3d} {r['per_fit_us']:10.1f} us/fit  x{r['ratio_vs_h1']:.2f}  "
              f"first call {r['first_call_s']:.1f} s")
    print("shared fit convergence (scaled gradient norm; HV=1 column gap vs SciPy float64):")
    for k, r in conv.items():
        print(f"  tie_steps={k:<4d} median {r['grad_norm_median']:.2e}  max {r['grad_norm_max']:.2e}  "
              f"gap {r['max_column_gap_vs_scipy']:.2e}")
    text = json.dumps(out, indent=1, default=float)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
