"""Hard EM at the distinct transitions' cells against the dense loop, bit for bit (issue 21).

With ``at_cells.patch`` (beside this file) applied to e5ba46a, ``em.fit_hard`` keeps its iterates at
the cells when ``track_objective=False`` and runs the dense loop when it is True; every other output
is meant to be the same. This fits the cumulative EM buffers of the first seeds of a default run
(``benchmarks/learning.real_data``) both ways, for 1, 3 and 10 epochs played and with
``update_hv0`` off and on, and compares the models and the results (``objective`` aside: only the
dense loop adds the pseudo-count term). Run from the checkout's root::

    git apply benchmarks/results/issue21-2026-12-24d/at_cells.patch
    python benchmarks/results/issue21-2026-12-24d/compare_at_cells.py 64

The last line says ``ALL EQUAL`` or how many outputs differ.
"""

from __future__ import annotations

import sys

sys.path.insert(0, "benchmarks")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from learning import real_data  # noqa: E402

import acslwl_jax  # noqa: E402,F401  (the AVX pin)
from acslwl_jax import params  # noqa: E402
from acslwl_jax.config import load_config  # noqa: E402
from acslwl_jax.engine import batching  # noqa: E402
from acslwl_jax.model import em  # noqa: E402

FIELDS = ("iterations", "loglik", "marginal_loglik", "max_change", "hv_assign", "converged")


def main(n: int) -> int:
    data, mask, _ = real_data(n, tying="none")
    cfg = load_config(overrides={"experiment.n_seeds": n})
    static, phase, _ = params.phase2_inputs(cfg)
    prior = params.paper_prior(cfg)
    t_max = cfg.experiment.t_max
    keys = jax.random.split(jax.random.PRNGKey(0), n)

    def fitter(track: bool, update_hv0: bool):
        return jax.jit(batching.blocked(lambda k, d, m, e: em.fit_hard(
            k, prior, d, m, m, phase.em, max_iters=static.em_max_iters, track_objective=track,
            update_hv0=update_hv0, prefix=em.Prefix(e, t_max))))

    differing = 0
    for update_hv0 in (False, True):
        at_cells, dense = fitter(False, update_hv0), fitter(True, update_hv0)
        for epochs in (1, 3, 10):
            played = jnp.arange(data.x.shape[1]) < epochs * t_max

            def keep(v, played=played):
                return jnp.where(played.reshape((1, -1) + (1,) * (v.ndim - 2)), v, jnp.zeros_like(v))

            d = em.Transitions(keep(data.x), keep(data.x_next), keep(data.action), keep(data.ip_hv),
                               keep(data.utility), data.valid & played[None], data.first & played[None])
            ma, ra = at_cells((keys, d, mask), jnp.int32(epochs))
            mb, rb = dense((keys, d, mask), jnp.int32(epochs))
            pairs = [("hv", ma.hv, mb.hv)]
            pairs += [(f"cpts[{c}]", a, b) for c, (a, b) in enumerate(zip(ma.cpts, mb.cpts, strict=True))]
            pairs += [(f, getattr(ra, f), getattr(rb, f)) for f in FIELDS]
            for name, a, b in pairs:
                a, b = np.asarray(a), np.asarray(b)
                if not np.array_equal(a, b):
                    differing += 1
                    gap = np.abs(a.astype(float) - b.astype(float)).max()
                    print(f"update_hv0={update_hv0} epochs={epochs} {name}: differs, largest gap {gap:.3g}")
            print(f"update_hv0={update_hv0} epochs={epochs}: mean iterations {np.asarray(ra.iterations).mean():.2f}",
                  flush=True)
    print("DIFFERENCES" if differing else "ALL EQUAL", differing)
    return differing


if __name__ == "__main__":
    sys.exit(1 if main(int(sys.argv[1]) if len(sys.argv) > 1 else 64) else 0)
