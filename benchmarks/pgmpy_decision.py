"""One phase-2 decision with pgmpy: what a user would write instead of the engine (``[bench]`` extra).

A decision, as the engine's step makes it (SPEC §2-§3): given the evidence ``x_t`` and the agent's
DDN (four observation variables, their copies at t+1, the binary hidden variable HV with parents
``x_t``, the decisions SF and SA), the expected utility of each of the 55 joint actions
``EU(a) = sum_x' P(x' | x_t, a) U(x', a)`` with HV marginalised, the MEU action, and the utility
surprise of the outcome: ``C_U`` from ``P_U``, the predictive distribution of the utility value
under the chosen action (eq:MEU, eq:Utility_surprise). pgmpy does the inference: one variable-
elimination query ``P(SF, SA, D', HA', BT', TVF' | x_t)`` with uniform priors on SF and SA (divided
out afterwards), which is cheaper than 55 separate queries; NumPy does the sums over outcomes. The
model is built once (not timed); every timed decision is one query plus the NumPy work.

:func:`check_against_engine` compares the EU table with ``ddn.expected_utility`` of the engine.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from acslwl_jax.model import ddn, surprise, utility
from acslwl_jax.vocab import N_SA, N_SF, OBS_CARDS, OBS_NAMES

NEXT = tuple(f"{v}_next" for v in OBS_NAMES)


def utility_table() -> np.ndarray:
    """``U[x'(220), a(55)]`` (float64) of every outcome and joint action (SPEC §2)."""
    xs = np.stack(np.unravel_index(np.arange(int(np.prod(OBS_CARDS))), OBS_CARDS), -1)
    acts = np.stack(np.unravel_index(np.arange(N_SF * N_SA), (N_SF, N_SA)), -1)
    u = utility.utility(jnp.asarray(xs)[:, None, :], jnp.asarray(acts)[None, :, :])
    return np.asarray(u, np.float64)


def build_network(model: ddn.DDN):
    """The DDN's two slices as a pgmpy ``DiscreteBayesianNetwork`` and its inference engine."""
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.inference import VariableElimination
    from pgmpy.models import DiscreteBayesianNetwork

    edges = [(v, "HV") for v in OBS_NAMES]
    for v, nxt in zip(OBS_NAMES, NEXT, strict=True):
        edges += [(v, nxt), ("SF", nxt), ("SA", nxt), ("HV", nxt)]
    net = DiscreteBayesianNetwork(edges)
    cpds = [TabularCPD(v, n, np.full((n, 1), 1.0 / n)) for v, n in zip(OBS_NAMES, OBS_CARDS, strict=True)]
    cpds += [TabularCPD("SF", N_SF, np.full((N_SF, 1), 1.0 / N_SF)),
             TabularCPD("SA", N_SA, np.full((N_SA, 1), 1.0 / N_SA))]
    hv = np.asarray(model.hv, np.float64).reshape(-1)
    cpds.append(TabularCPD("HV", 2, np.stack([1.0 - hv, hv]), evidence=list(OBS_NAMES),
                           evidence_card=list(OBS_CARDS)))
    for v, nxt, n, t in zip(OBS_NAMES, NEXT, OBS_CARDS, model.cpts, strict=True):
        table = np.asarray(t, np.float64)  # T[x', x, sf, sa, h]
        cpds.append(TabularCPD(nxt, n, table.reshape(n, -1), evidence=[v, "SF", "SA", "HV"],
                               evidence_card=[n, N_SF, N_SA, 2]))
    net.add_cpds(*cpds)
    net.check_model()
    return net, VariableElimination(net)


def decide(infer, x, u_table: np.ndarray, x_next=None, p_floor=1e-12, v_floor=1e-12) -> dict:
    """One decision at evidence ``x`` (4 ints): EU[55], the MEU action and, given the observed
    outcome ``x_next``, the utility surprise C_U."""
    q = infer.query(["SF", "SA", *NEXT], evidence=dict(zip(OBS_NAMES, map(int, x), strict=True)),
                    joint=True, show_progress=False)
    q = q.copy()
    order = ["SF", "SA", *NEXT]
    values = np.transpose(q.values, [q.variables.index(v) for v in order])  # [5, 11, 5, 11, 2, 2]
    cond = values.reshape(N_SF * N_SA, -1) * (N_SF * N_SA)  # P(x' | x, a): divide out the prior
    eu = np.einsum("ax,xa->a", cond, u_table)
    a = int(np.argmax(eu))
    out = {"eu": eu, "action": a, "meu": float(eu[a])}
    if x_next is not None:
        j = int(np.ravel_multi_index(tuple(x_next), OBS_CARDS))
        groups = np.asarray(utility.UTILITY_GROUP).reshape(-1)
        p_u = np.bincount(groups, weights=cond[a], minlength=len(utility.UTILITY_VALUES))
        c_u = surprise.utility_surprise(jnp.asarray(p_u, jnp.float32), int(groups[j]),
                                        float(u_table[j, a]), out["meu"], p_floor, v_floor)
        out["c_u"] = float(c_u)
    return out


def check_against_engine(model: ddn.DDN, infer, u_table, xs) -> float:
    """Largest |EU_pgmpy - EU_engine| over the evidence states ``xs`` (float32 engine)."""
    worst = 0.0
    for x in xs:
        eng = np.asarray(ddn.expected_utility(model, jnp.asarray(x, jnp.int32)), np.float64).reshape(-1)
        worst = max(worst, float(np.max(np.abs(decide(infer, x, u_table)["eu"] - eng))))
    return worst


def bench_decision(model: ddn.DDN, n_decisions: int = 20, seed: int = 0) -> dict:
    """Time ``n_decisions`` pgmpy decisions at random evidence states (model built once)."""
    import pgmpy

    rng = np.random.default_rng(seed)
    xs = np.stack([rng.integers(0, n, n_decisions) for n in OBS_CARDS], -1)
    nxt = np.stack([rng.integers(0, n, n_decisions) for n in OBS_CARDS], -1)
    t0 = time.perf_counter()
    net, infer = build_network(model)
    u_table = utility_table()
    build_s = time.perf_counter() - t0
    decide(infer, xs[0], u_table, nxt[0])  # warm-up (imports, caches)
    times = []
    for x, xn in zip(xs, nxt, strict=True):
        t = time.perf_counter()
        decide(infer, x, u_table, xn)
        times.append(time.perf_counter() - t)
    max_diff = check_against_engine(model, infer, u_table, xs[:3])
    return {"library": "pgmpy", "version": pgmpy.__version__, "n_decisions": n_decisions,
            "build_s": build_s, "times_s": times, "median_s": float(np.median(times)),
            "decisions_per_s": 1.0 / float(np.median(times)), "max_abs_eu_diff_vs_engine": max_diff,
            "what": "one VE query P(SF,SA,x'|x_t) + EU over 55 actions + MEU + P_U and C_U"}
