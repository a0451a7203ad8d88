"""Established latent-variable discovery on the engine's own trajectories (the ``[compare]`` extra).

The paper's future work asks for "a comparative study of ACSLWL with existing causal structure
learning methods that deal with latent variables". This module runs causal-learn's FCI (Spirtes,
Meek and Richardson 1995; Zhang 2008) on each traced seed's phase-2 transitions and asks the
question ACSLWL answers with its hidden variable HV: is there a latent common cause of BT and D at
t+1 given x_t and the action? The same seeds' ACSLWL verdicts come from the run's seeds table, so
both methods are scored on the same trajectories.

The dataset of seed i (:func:`transitions`): every executed step of every epoch of the seed (pooled
over epochs, as ACSLWL's cumulative EM data, SPEC §5), one row ``(D, HA, BT, TVF, SF, SA, D', HA',
BT', TVF')``: the discretised observation x_t, the action a_t = (SF, SA) and x_{t+1}, shape
``int[n_steps, 10]``. FCI runs on it with a discrete conditional-independence test (Pearson's
chi-square or the G-test, ``alpha``) and, by default, the temporal tiers x_t < a_t < x_{t+1} as
background knowledge (nothing at t+1 causes anything at t or the action).

The rule (:func:`latent_marks`, docs/model-choices.md "FCI's latent mark"):

* ``latent_BT_D`` (the headline): the PAG edge between BT' and D' is bidirected, ``BT' <-> D'``:
  FCI asserts that neither causes the other and they share a latent cause;
* ``possible_latent_BT_D``: BT' and D' are adjacent and neither end is a tail (``<->``, ``o->``,
  ``<-o`` or ``o-o``): a latent common cause is consistent with the PAG (it is as consistent with a
  direct effect between them);
* ``any_latent``: the PAG has a bidirected edge anywhere (the false-alarm measure where BT never
  varies, as without the fence).

``method="lpcmci"`` (:func:`lpcmci_seed`) asks tigramite's LPCMCI the same of the contemporaneous
BT_t - D_t link of each seed's epochs read as a time series. Layer: output (it reads the result
tables; :func:`acslwl_jax.compare_discovery` in the API resolves a run or its directory to them).
"""

from __future__ import annotations

import contextlib
import io
import time
from collections.abc import Sequence

import numpy as np
import pandas as pd

from acslwl_jax.output.stats import rate
from acslwl_jax.vocab import OBS_NAMES

#: The methods :func:`discovery_table` runs: causal-learn's FCI on the pooled transitions, tigramite's
#: LPCMCI on the epochs as a multiple-realisation time series.
METHODS = ("fci", "lpcmci")
#: FCI's discrete conditional-independence tests (causal-learn's names).
TESTS = ("chisq", "gsq")
#: The transition's variables: x_t, a_t, x_{t+1} (node names; ``'`` marks t+1).
X_T = tuple(OBS_NAMES)
ACTION = ("SF", "SA")
X_NEXT = tuple(f"{v}'" for v in OBS_NAMES)
NODES = X_T + ACTION + X_NEXT
#: The variables of the question alone: D and BT at t and t+1 and the action.
FOCUSED = ("D", "BT", "SF", "SA", "D'", "BT'")
#: The steps.parquet column of each node.
COLUMN = {**{v: v for v in X_T}, "SF": "sf", "SA": "sa", **{f"{v}'": f"{v}_next" for v in OBS_NAMES}}
#: The pair ACSLWL's HV relates in the fence world (SPEC §7 claim 2: the structure {BT, D}).
PAIR = ("BT'", "D'")
INSTALL = {"fci": "python3 -m pip install 'acslwl-jax[compare]' (or: python3 -m pip install causal-learn)",
           "lpcmci": "python3 -m pip install 'acslwl-jax[compare]' (or: python3 -m pip install tigramite)"}


class DiscoveryError(ValueError):
    """A run that cannot be compared as asked (no trace of the seeds, an unknown method or test)."""


def _fci():
    try:
        from causallearn.search.ConstraintBased.FCI import fci
    except ImportError:
        raise DiscoveryError(f"method='fci' needs causal-learn, which is not installed: {INSTALL['fci']}") from None
    return fci


def _lpcmci():
    try:
        from tigramite import data_processing
        from tigramite.independence_tests.gsquared import Gsquared
        from tigramite.lpcmci import LPCMCI
    except ImportError:
        raise DiscoveryError(f"method='lpcmci' needs tigramite, which is not installed: {INSTALL['lpcmci']}") from None
    return data_processing, Gsquared, LPCMCI


def transitions(steps: pd.DataFrame, seed: int, nodes: Sequence[str] = NODES) -> np.ndarray:
    """One seed's executed phase-2 transitions pooled over its epochs, as a discrete dataset.

    Args:
      steps: a run's steps table (``steps.parquet``, columns ``acslwl_jax.output.tables.STEP_COLUMNS``).
      seed: the global seed index.
      nodes: the variables, names from :data:`NODES` (default all ten: x_t, a_t, x_{t+1}).

    Returns:
      int64[n_steps, len(nodes)]: one row per executed step (``active``), in (epoch, t) order.
    """
    rows = steps[(steps["seed"].to_numpy() == seed) & steps["active"].to_numpy(bool)]
    rows = rows.sort_values(["epoch", "t"], kind="stable")
    return np.column_stack([rows[COLUMN[n]].to_numpy(np.int64) for n in nodes]) if len(rows) else \
        np.zeros((0, len(nodes)), np.int64)


def tiers_knowledge(nodes):
    """causal-learn background knowledge of the temporal tiers: x_t (tier 0) < a_t (1) < x_{t+1} (2).

    ``nodes``: causal-learn ``GraphNode`` objects named as :data:`NODES`. An edge from a later tier to
    an earlier one is forbidden; causal-learn then orients every cross-tier edge forward (its
    ``fci_orient_bk``), so FCI's own marks are left only on edges within a tier (BT' - D' is one)."""
    from causallearn.utils.PCUtils.BackgroundKnowledge import BackgroundKnowledge

    bk = BackgroundKnowledge()
    for node in nodes:
        name = node.get_name()
        bk.add_node_to_tier(node, 2 if name.endswith("'") else 1 if name in ACTION else 0)
    return bk


def fci_pag(data: np.ndarray, names: Sequence[str], alpha: float = 0.05, test: str = "chisq",
            tiers: bool = True):
    """FCI's PAG over ``names`` from ``data`` (int[n, len(names)]), causal-learn's ``fci``.

    Columns constant in ``data`` carry no information for a CI test and are left out of the search
    (they appear in no edge). causal-learn prints while it orients; that text is swallowed here.

    Returns:
      ``(graph, kept)``: the causal-learn ``GeneralGraph`` (None when fewer than two columns vary)
      and the names it was run on.
    """
    fci = _fci()
    if test not in TESTS:
        raise DiscoveryError(f"test must be one of {', '.join(TESTS)}, got {test!r}")
    if not 0.0 < float(alpha) < 1.0:
        raise DiscoveryError(f"alpha must be in (0, 1), got {alpha!r}")
    data = np.asarray(data)
    varies = [j for j in range(data.shape[1]) if data.shape[0] and np.unique(data[:, j]).size > 1]
    kept = [names[j] for j in varies]
    if len(kept) < 2:
        return None, kept
    sub = data[:, varies]
    with contextlib.redirect_stdout(io.StringIO()):
        if tiers:
            from causallearn.graph.GraphNode import GraphNode

            nodes = []
            for i, name in enumerate(kept):
                node = GraphNode(name)
                node.add_attribute("id", i)
                nodes.append(node)
            bk = tiers_knowledge(nodes)
            graph, _ = fci(sub, test, float(alpha), show_progress=False, node_names=kept, background_knowledge=bk)
        else:
            graph, _ = fci(sub, test, float(alpha), show_progress=False, node_names=kept)
    return graph, kept


def edge_text(graph, a: str, b: str) -> str:
    """The PAG edge between ``a`` and ``b`` as ``"a <-> b"``, ``"a o-> b"``, ... ; ``"none"`` when not
    adjacent (or not in the graph)."""
    from causallearn.graph.Endpoint import Endpoint

    if graph is None:
        return "none"
    names = [n.get_name() for n in graph.get_nodes()]
    if a not in names or b not in names:
        return "none"
    na, nb = graph.get_node(a), graph.get_node(b)
    edge = graph.get_edge(na, nb)
    if edge is None:
        return "none"
    def mark(end, arrow: str) -> str:
        return arrow if end == Endpoint.ARROW else "-" if end == Endpoint.TAIL else "o"

    # get_endpoint(x, y): the mark at y's end of the x - y edge
    return f"{a} {mark(graph.get_endpoint(nb, na), '<')}-{mark(graph.get_endpoint(na, nb), '>')} {b}"


def latent_marks(graph, a: str = PAIR[0], b: str = PAIR[1]) -> tuple[bool, bool, str]:
    """FCI's verdict on a latent common cause of ``a`` and ``b``: ``(latent, possible, edge)``.

    ``latent``: the edge is bidirected ``a <-> b`` (arrowheads at both ends: neither is an ancestor of
    the other, so their dependence needs a latent common cause). ``possible``: adjacent with no tail
    at either end (``<->``, ``o->``, ``<-o``, ``o-o``). ``edge``: :func:`edge_text`.
    """
    text = edge_text(graph, a, b)
    if text == "none":
        return False, False, text
    mark = text.split(" ")[1]
    ends = (mark[0], mark[-1])
    return ends == ("<", ">"), "-" not in ends, text


def bidirected(graph) -> list[str]:
    """Every bidirected edge ``a <-> b`` of a PAG (a latent common cause asserted), sorted."""
    if graph is None:
        return []
    names = [n.get_name() for n in graph.get_nodes()]
    return sorted(f"{a} <-> {b}" for i, a in enumerate(names) for b in names[i + 1:]
                  if latent_marks(graph, a, b)[0])


def fci_seed(steps: pd.DataFrame, seed: int, alpha: float = 0.05, test: str = "chisq", tiers: bool = True,
             nodes: Sequence[str] = NODES) -> dict:
    """FCI on one seed's transitions: ``{seed, n_samples, runtime_s, fci_latent_BT_D,
    fci_possible_latent_BT_D, fci_edge_BT_D, fci_any_latent, fci_bidirected}`` (runtime: wall seconds
    of the search alone; ``fci_any_latent``: the PAG has a bidirected edge anywhere, listed in
    ``fci_bidirected`` joined by ``"; "``)."""
    data = transitions(steps, seed, nodes)
    start = time.perf_counter()
    graph, _ = fci_pag(data, list(nodes), alpha, test, tiers)
    runtime = time.perf_counter() - start
    latent, possible, text = latent_marks(graph)
    both = bidirected(graph)
    return {"seed": int(seed), "n_samples": int(data.shape[0]), "runtime_s": float(runtime),
            "fci_latent_BT_D": bool(latent), "fci_possible_latent_BT_D": bool(possible), "fci_edge_BT_D": text,
            "fci_any_latent": bool(both), "fci_bidirected": "; ".join(both)}


#: LPCMCI's variables: the observation and the action at each time step.
SERIES = X_T + ACTION


def series(steps: pd.DataFrame, seed: int) -> dict[int, np.ndarray]:
    """One seed's epochs as time series for LPCMCI: ``{epoch: float[n_steps_e, 6]}`` over :data:`SERIES`
    (row t: x_t and a_t of executed step t; the epochs are independent realisations of one process)."""
    rows = steps[(steps["seed"].to_numpy() == seed) & steps["active"].to_numpy(bool)]
    rows = rows.sort_values(["epoch", "t"], kind="stable")
    cols = [COLUMN[n] for n in SERIES]
    return {int(e): g[cols].to_numpy(np.float64) for e, g in rows.groupby("epoch", sort=True) if len(g) > 2}


def lpcmci_seed(steps: pd.DataFrame, seed: int, alpha: float = 0.05, tau_max: int = 1) -> dict:
    """tigramite's LPCMCI (Gerhardus and Runge 2020) on one seed's epochs with the analytic G-test
    (``Gsquared``), ``tau_max`` lags, ``pc_alpha = alpha``.

    The link asked about is the contemporaneous BT_t - D_t of the lag-``tau_max`` time-series PAG:
    ``graph[BT, D, 0]``, both variables at the same time given the past (x_{t-1}, a_{t-1}), the series
    counterpart of FCI's BT' - D' given x_t, a_t. ``latent``: ``<->``; ``possible``: adjacent with no
    tail mark (LPCMCI's ``o``, ``x`` and arrow marks). Returns the columns of :func:`fci_seed` with the
    ``lpcmci_`` prefix."""
    data_processing, gsquared, lpcmci = _lpcmci()
    data = series(steps, seed)
    n = int(sum(len(v) for v in data.values()))
    varies = [j for j in range(len(SERIES)) if np.unique(np.concatenate([v[:, j] for v in data.values()])).size > 1] \
        if data else []
    names = [SERIES[j] for j in varies]
    start = time.perf_counter()
    text, both = "none", []
    if len(names) >= 2:
        frame = data_processing.DataFrame({k: v[:, varies] for k, v in data.items()}, analysis_mode="multiple",
                                          var_names=names)
        with contextlib.redirect_stdout(io.StringIO()):
            graph = lpcmci(dataframe=frame, cond_ind_test=gsquared(significance="analytic"), verbosity=0
                           ).run_lpcmci(tau_max=int(tau_max), pc_alpha=float(alpha))["graph"]
        if {"BT", "D"} <= set(names):
            mark = str(graph[names.index("BT"), names.index("D"), 0])
            text = f"BT {mark} D" if mark else "none"
        both = sorted(f"{names[i]}(t-{lag}) <-> {names[j]}(t)" if lag else f"{names[i]} <-> {names[j]}"
                      for i in range(len(names)) for j in range(len(names)) for lag in range(int(tau_max) + 1)
                      if str(graph[i, j, lag]) == "<->" and (lag > 0 or i < j))
    runtime = time.perf_counter() - start
    mark = text.split(" ")[1] if text != "none" else ""
    latent = mark == "<->"
    possible = bool(mark) and mark[0] != "-" and mark[-1] != "-"
    return {"seed": int(seed), "n_samples": n, "runtime_s": float(runtime), "lpcmci_latent_BT_D": latent,
            "lpcmci_possible_latent_BT_D": possible, "lpcmci_edge_BT_D": text, "lpcmci_any_latent": bool(both),
            "lpcmci_bidirected": "; ".join(both)}


def acslwl_verdicts(seeds: pd.DataFrame) -> pd.DataFrame:
    """ACSLWL's answer per seed from a seeds table: ``seed``, ``acslwl_detected`` (a latent event in any
    epoch), ``acslwl_hv_added`` (the HV was added: ``detect_epoch >= 0``) and ``acslwl_BT_D`` (the final
    HV relates exactly {D, BT}: ``structure_set == "D+BT"``)."""
    g = seeds.groupby("seed", sort=True)
    out = pd.DataFrame({"acslwl_detected": g["detected"].any(),
                        "acslwl_hv_added": g["detect_epoch"].first() >= 0,
                        "acslwl_BT_D": g["structure_set"].first().astype(str) == "D+BT"})
    return out.reset_index()


def discovery_table(steps: pd.DataFrame, seeds: pd.DataFrame, seed_ids: Sequence[int] | None = None,
                    method: str = "fci", alpha: float = 0.05, test: str = "chisq", tiers: bool = True,
                    nodes: Sequence[str] = NODES, tau_max: int = 1, progress=None) -> pd.DataFrame:
    """The method's verdict on every traced seed beside ACSLWL's: one row per seed.

    Args:
      steps, seeds: a run's steps and seeds tables.
      seed_ids: the seeds to compare (default every seed with a trace in ``steps``).
      method: ``"fci"`` or ``"lpcmci"`` (:data:`METHODS`).
      alpha: the CI tests' level (FCI's ``alpha``, LPCMCI's ``pc_alpha``).
      test, tiers, nodes: FCI's CI test (:data:`TESTS`), temporal tiers, variables (:data:`NODES`,
        :data:`FOCUSED`).
      tau_max: LPCMCI's largest lag.
      progress: called as ``progress(done, total)`` after each seed, or None.

    Returns:
      columns ``seed, n_samples, runtime_s, {method}_latent_BT_D, {method}_possible_latent_BT_D,
      {method}_edge_BT_D, acslwl_detected, acslwl_hv_added, acslwl_BT_D``.

    Raises:
      DiscoveryError: an unknown method or test, a seed without trace (the message names
        ``output.trace_seeds``), an unknown node, or the method's package missing.
    """
    if method not in METHODS:
        raise DiscoveryError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "fci":
        unknown = [n for n in nodes if n not in COLUMN]
        if unknown or not {*PAIR} <= set(nodes):
            raise DiscoveryError(f"nodes must be names from {', '.join(NODES)} including {' and '.join(PAIR)}, "
                                 f"got {list(nodes)}")
        if test not in TESTS:
            raise DiscoveryError(f"test must be one of {', '.join(TESTS)}, got {test!r}")
        _fci()
    else:
        _lpcmci()
    if not 0.0 < float(alpha) < 1.0:
        raise DiscoveryError(f"alpha must be in (0, 1), got {alpha!r}")
    traced = np.unique(steps["seed"].to_numpy()) if steps is not None and len(steps) else np.zeros(0, np.int64)
    wanted = traced if seed_ids is None else np.asarray(list(seed_ids), np.int64)
    missing = np.setdiff1d(wanted, traced)
    if wanted.size == 0 or missing.size:
        what = "no seed is traced" if traced.size == 0 else \
            f"seeds {', '.join(map(str, missing[:5]))}{' ...' if missing.size > 5 else ''} have no trace"
        raise DiscoveryError(f"output.trace_seeds: {what} in the run's steps table; rerun with "
                             f"output.trace_seeds >= the seeds to compare (experiment.n_seeds for all)")
    rows = []
    for i, s in enumerate(wanted):
        if method == "fci":
            rows.append(fci_seed(steps, int(s), alpha, test, tiers, nodes))
        else:
            rows.append(lpcmci_seed(steps, int(s), alpha, tau_max))
        if progress is not None:
            progress(i + 1, wanted.size)
    out = pd.DataFrame(rows)
    return out.merge(acslwl_verdicts(seeds[seeds["seed"].isin(wanted)]), on="seed", how="left")


#: What :func:`summary` reports: (per-seed column, description); ``{m}`` is the method.
SUMMARY_ROWS = (
    ("{m}_latent_BT_D", "{M}: BT <-> D at t+1 (a latent common cause asserted)"),
    ("{m}_possible_latent_BT_D", "{M}: BT and D at t+1 adjacent, no tail (a latent cause possible)"),
    ("{m}_any_latent", "{M}: a bidirected edge anywhere (some latent common cause asserted)"),
    ("acslwl_detected", "ACSLWL: a latent event in any epoch"),
    ("acslwl_hv_added", "ACSLWL: the HV added"),
    ("acslwl_BT_D", "ACSLWL: the final HV relates exactly {{BT, D}}"),
)


def method_of(table: pd.DataFrame) -> str:
    """The method whose verdicts ``table`` holds (from its ``*_latent_BT_D`` column)."""
    for m in METHODS:
        if f"{m}_latent_BT_D" in table.columns:
            return m
    raise DiscoveryError("the table holds no method's verdicts (no *_latent_BT_D column)")


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Rates over the seeds of :func:`discovery_table` with Wilson 95 % intervals, and the runtime.

    Returns:
      one row per :data:`SUMMARY_ROWS` entry, columns ``metric, description, rate, lo, hi, k, n``,
      then ``runtime_s`` (rate = median wall seconds of the method per seed, lo / hi the min / max)
      and ``n_samples`` (median transitions per seed, min / max).
    """
    m = method_of(table)
    recs = []
    for col, desc in SUMMARY_ROWS:
        col, desc = col.format(m=m), desc.format(M=m.upper())
        r = rate(table[col].fillna(False).to_numpy(bool))
        recs.append({"metric": col, "description": desc, "rate": r["rate"], "lo": r["lo"], "hi": r["hi"],
                     "k": r["k"], "n": r["n"]})
    for col, desc in (("runtime_s", f"{m.upper()} wall seconds per seed: median [min, max]"),
                      ("n_samples", "transitions per seed: median [min, max]")):
        v = table[col].to_numpy(np.float64)
        recs.append({"metric": col, "description": desc, "rate": float(np.median(v)), "lo": float(v.min()),
                     "hi": float(v.max()), "k": int(v.size), "n": int(v.size)})
    return pd.DataFrame(recs)


def format_summary(df: pd.DataFrame) -> str:
    """:func:`summary` as a text table: ``metric  rate [lo, hi]  (k/n)  description``."""
    width = max(len(m) for m in df["metric"])
    lines = []
    for r in df.itertuples(index=False):
        if r.metric in ("runtime_s", "n_samples"):
            fmt = "{:.3g}" if r.metric == "runtime_s" else "{:.0f}"
            val = f"{fmt.format(r.rate)} [{fmt.format(r.lo)}, {fmt.format(r.hi)}]"
            lines.append(f"{r.metric:<{width}}  {val:<22} (n={r.n})  {r.description}")
        else:
            val = f"{r.rate:.3f} [{r.lo:.3f}, {r.hi:.3f}]"
            lines.append(f"{r.metric:<{width}}  {val:<22} ({r.k}/{r.n})  {r.description}")
    return "\n".join(lines)


def markdown_rows(entries: Sequence[tuple[str, str, pd.DataFrame]]) -> str:
    """A markdown table of several :func:`summary` results: one row per (run, method) entry.

    ``entries``: ``(world, call, summary)`` with ``world`` the run's label (with its ``acslwl-run``
    command) and ``call`` the :func:`acslwl_jax.compare_discovery` call that gave ``summary``.
    Columns: the method's strict and possible rates, ACSLWL's detected, HV-added and {BT, D} rates on
    the same seeds (each ``rate [Wilson 95 %] k/n``), seeds, median runtime per seed [min, max]."""

    def cell(s: pd.DataFrame, metric: str) -> str:
        r = s.set_index("metric").loc[metric]
        return f"{r.rate:.3f} [{r.lo:.3f}, {r.hi:.3f}] {int(r.k)}/{int(r.n)}"

    head = ("| world (run command) | comparison | method: BT <-> D | method: latent possible | method: any <-> | "
            "ACSLWL: latent event | ACSLWL: HV added | ACSLWL: HV relates {BT, D} | seeds | "
            "runtime s/seed, median [min, max] | transitions/seed |")
    lines = [head, "|" + "---|" * 11]
    for world, call, s in entries:
        m = str(s["metric"].iloc[0]).split("_")[0]
        rt = s.set_index("metric").loc["runtime_s"]
        ns = s.set_index("metric").loc["n_samples"]
        lines.append(f"| {world} | `{call}` | {cell(s, f'{m}_latent_BT_D')} | {cell(s, f'{m}_possible_latent_BT_D')} "
                     f"| {cell(s, f'{m}_any_latent')} "
                     f"| {cell(s, 'acslwl_detected')} | {cell(s, 'acslwl_hv_added')} | {cell(s, 'acslwl_BT_D')} "
                     f"| {int(rt.n)} | {rt.rate:.3g} [{rt.lo:.3g}, {rt.hi:.3g}] "
                     f"| {ns.rate:.0f} [{ns.lo:.0f}, {ns.hi:.0f}] |")
    return "\n".join(lines)


def edge_counts(table: pd.DataFrame) -> str:
    """How often each BT - D edge type occurred: ``"none 250, BT' o-o D' 6"`` (most frequent first)."""
    m = method_of(table)
    counts = table[f"{m}_edge_BT_D"].value_counts()
    return ", ".join(f"`{k}` {v}" for k, v in counts.items())


def bidirected_counts(table: pd.DataFrame, top: int = 5) -> str:
    """The ``top`` most frequent bidirected edges over the seeds (``"D(t-1) <-> D(t)" 8, ...``);
    ``"none"`` when no seed has one."""
    m = method_of(table)
    edges = table[f"{m}_bidirected"].fillna("").astype(str).str.split("; ").explode()
    counts = edges[edges != ""].value_counts().head(top)
    return ", ".join(f"`{k}` {v}" for k, v in counts.items()) if len(counts) else "none"
