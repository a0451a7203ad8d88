"""docs/configuration.md from acslwl_jax/config.py (and conf/sweep/*.yaml, conf/search/*.yaml): :func:`render`.

The driver is ``scripts/gen_config_docs.py``::

    python3 scripts/gen_config_docs.py           # rewrite docs/configuration.md
    python3 scripts/gen_config_docs.py --check   # exit 1 when the committed file is out of date

For every key of every group (the dataclasses of ``acslwl_jax.config.Config``): the type (the
annotation as written), the default (from the dataclass), the meaning (the field's trailing comment
in the source, read with ``ast`` + ``tokenize``; :data:`MEANINGS` only for fields without one) and
the allowed values (:data:`ALLOWED`, hand-written; choices are read from the validator's constants).
``tests/test_config_docs.py`` feeds every entry's ``bad`` values to ``load_config`` and checks the
validator rejects each one naming the key (and accepts the ``good`` ones), that every schema key has
an entry, and that the committed file equals :func:`render`'s output.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import math
import pathlib
import tokenize
from typing import Any

from acslwl_jax import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]  # the checkout (the package is installed editable)
DOC = ROOT / "docs" / "configuration.md"
CONF = pathlib.Path(__file__).resolve().parent / "conf"


@dataclasses.dataclass(frozen=True)
class Allowed:
    """What a key accepts, and values that show it (checked by tests/test_config_docs.py).

    Attributes:
      text: the allowed range as documented.
      bad: values ``load_config`` must reject with a ConfigError naming this key
        (or, with ``checked="schema"``, values Hydra's typed schema must reject at composition).
      good: values that must be accepted (with ``context``).
      context: other keys set while checking (e.g. ``agent.cpt_file`` for ``initial_ddn=file``).
      checked: ``"validator"`` (config.load_config) or ``"schema"`` (Hydra's type check only).
    """

    text: str
    bad: tuple = ()
    good: tuple = ()
    context: tuple = ()  # ((key, value), ...)
    checked: str = "validator"


def choice(constant: str, **kw) -> Allowed:
    """An Allowed for a key whose values are the validator's constant ``config.<constant>``."""
    values = tuple(getattr(config_lib, constant))
    return Allowed("one of " + ", ".join(f"`{v}`" for v in values), bad=("bogus",), good=values,
                   **kw)


def _interval(text: str, bad, good) -> Allowed:
    return Allowed(text, bad=tuple(bad), good=tuple(good))


NAN = math.nan
INF = math.inf
UNDOCUMENTED = Allowed("**undocumented: add the key to ALLOWED in acslwl_jax/config_docs.py**")
ANY_BOOL = Allowed("`true` or `false`", bad=("maybe",), good=(True, False), checked="schema")

ALLOWED: dict[str, Allowed] = {
    # env
    "env.kind": choice("ENV_KINDS"),
    "env.width": _interval("(0, 1e6]", [0.0, -1.0, 2e6, NAN, "wide"], [20.0, 1e6]),
    "env.height": _interval("(0, 1e6]", [0.0, -1.0, 2e6, INF], [20.0, 1e6]),
    "env.target": Allowed("a pair `[x, y]` in the arena `[0, width] x [0, height]`, not "
                          "overlapping the fence (agent square against the spikes)",
                          bad=([1.0], [20.0, 7.5], [4.5, 7.5], [NAN, 7.5]), good=([9.0, 7.5],)),
    "env.start": Allowed("a pair `[x, y]` in the arena, not overlapping the fence",
                         bad=([1.0], [-1.0, 7.5], [4.5, 7.5]), good=([1.0, 10.0], [0.0, 0.0])),
    "env.orientation": _interval("any finite number", [NAN, INF, "north"], [0.0, 3.14]),
    "env.agent_side": Allowed("(0, min(width, height)); the start and the target must stay clear "
                              "of the fence", bad=(0.0, -1.0, 10.0, 12.0), good=(0.1, 1.0, 5.0)),
    "env.barrier": ANY_BOOL,
    "env.barrier_start": Allowed("a pair `[x, y]` in the arena (with `env.barrier=true`); with "
                                 "`env.barrier_end` a non-empty axis-aligned segment (same x or same y)",
                                 bad=([1.0], [NAN, 1.5], [4.5, -3.0]),
                                 good=([4.5, 0.5], [4.5, 10.0])),
    "env.barrier_end": Allowed("a pair `[x, y]` in the arena (with `env.barrier=true`): same x "
                               "(vertical) or same y (horizontal) as `env.barrier_start`, not both",
                               bad=([5.0, 15.0], [4.5, 1.5], [1.0], [4.5, 1e5]), good=([4.5, 10.0],)),
    "env.spike_gap": _interval(f"(0, length of the barrier], and at most {config_lib.MAX_SPIKES} spikes "
                               "(length / gap + 1)", [0.0, -0.5, 14.0, 0.001], [0.1, 13.5]),
    "env.spike_length": _interval("[0, 1e6]; the start and the target must stay clear of the fence",
                                  [-0.1, 2e6], [0.0, 1.0]),
    "env.tactile_range": _interval("[0, 1e6]", [-1.0, 2e6], [0.0, 5.0]),
    "env.visual_range": _interval("[0, 1e6]", [-1.0, 2e6], [0.0, 5.0]),
    "env.reach_radius": _interval("(0, hypot(width, height)]", [0.0, -1.0, 100.0], [0.1, 18.0]),
    "env.map_bounds": choice("MAP_BOUNDS"),
    "env.patch": ANY_BOOL,
    "env.patch_box": Allowed("[x0, y0, x1, y1], finite, x0 < x1 and y0 < y1",
                             bad=([1, 2, 3], [3.0, 0.0, 1.0, 1.0], [0, 0, 1, "a"]),
                             good=([0.5, 5.5, 3.0, 9.5], [-5.0, -5.0, -1.0, -1.0])),
    "env.patch_factor": _interval("[0, 1]", [-0.1, 1.5, NAN], [0.0, 0.3, 1.0]),
    "env.sensor_noise": _interval("[0, 10] (SD in bins of D and HA)", [-0.1, 11.0, NAN, "loud"], [0.0, 0.5, 10.0]),
    "env.actuator_noise": _interval("[0, 10] (SD in distance units)", [-0.1, 11.0, INF], [0.0, 0.25, 10.0]),
    # world
    "world.effect": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "world.parents": Allowed("distinct names among `D`, `HA`, `BT`, `TVF`",
                             bad=(["X"], ["D", "D"]), good=([], ["TVF"])),
    "world.children": Allowed("distinct names among `D`, `HA`, `BT`, `TVF`; at least one when "
                              "`world.effect` > 0", bad=(["X"], ["BT", "BT"]), good=(["HA"],)),
    "world.latent_rate": _interval("[0, 1]", [-0.1, 1.5], [0.0, 1.0]),
    "world.switch": choice("WORLD_SWITCHES"),
    # agent
    "agent.p": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "agent.initial_ddn": choice("INITIAL_DDNS", context=(("agent.cpt_file", "prior.npz"),)),
    "agent.cpt_file": Allowed("a path to an `.npz` file; required when `agent.initial_ddn=file` "
                              "(the job checks it exists, holds the four arrays with the right "
                              "shapes, and that every column sums to 1)",
                              bad=(None, ""), good=("prior.npz",),
                              context=(("agent.initial_ddn", "file"),)),
    "agent.l_left": _interval("[0, 1]", [-0.1, 1.1, NAN], [0.0, 1.0]),
    "agent.l_straight": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "agent.l_right": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "agent.c_straight": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "agent.c_aside": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "agent.zero_mass": Allowed("[0, 1]; 0 unless `agent.initial_ddn=paper` (it smooths the paper prior)",
                               bad=(-0.01, 1.5, NAN), good=(0.0, 0.03, 1.0)),
    "agent.horizon": Allowed(f"an integer in [1, {config_lib.MAX_HORIZON}]",
                             bad=(0, -1, 2.5, config_lib.MAX_HORIZON + 1), good=(1, 5, config_lib.MAX_HORIZON)),
    "agent.gamma": _interval("[0, 1]", [-0.1, 1.1, NAN], [0.0, 0.9, 1.0]),
    "agent.d_up": _interval("[0, 1/3] (so that every D column stays a distribution)", [-0.1, 0.34],
                            [0.0, 0.3]),
    # utility
    "utility.depth": _interval("[-100, 0]", [0.5, -101.0, NAN], [-100.0, 0.0]),
    "utility.heading": _interval("[-100, 0]", [0.5, -101.0], [-100.0, 0.0]),
    "utility.tvf": _interval("[0, 100]", [-1.0, 101.0], [0.0, 100.0]),
    "utility.bump": _interval("[-100, 100]", [-101.0, 101.0], [-100.0, 100.0]),
    "utility.energy_scale": _interval("[0, 10]", [-0.1, 11.0], [0.0, 10.0]),
    # surprise
    "surprise.alpha": _interval("(0, 1)", [0.0, 1.0, -0.5], [1e-6, 0.5]),
    "surprise.p_floor": _interval("(0, 1e-3]", [0.0, 0.01], [1e-30, 1e-3]),
    "surprise.v_floor": _interval("(0, 1e-3]", [0.0, 0.01], [1e-30, 1e-3]),
    "surprise.detect_threshold": Allowed("`null` (= 1 - alpha/2) or [0.5, 1)",
                                         bad=(0.4, 1.0, NAN), good=(None, 0.5, 0.99)),
    "surprise.test": choice("TEST_MODES"),
    "surprise.min_rejections": Allowed("an integer >= 1", bad=(0, 1.5, -2), good=(1, 3)),
    "surprise.calibration": choice("CALIBRATIONS"),
    "surprise.calibration_seeds": Allowed("an integer >= 32", bad=(0, 31, 2.5), good=(32, 4096)),
    # em
    "em.method": choice("EM_METHODS"),
    "em.init": choice("EM_INITS"),
    "em.kappa": _interval("[0, 1e9]", [-1.0, 2e9, NAN], [0.0, 1e9]),
    "em.update_hv0": ANY_BOOL,
    "em.tol": _interval("(0, 1]", [0.0, 1.5], [1e-12, 1.0]),
    "em.max_iters": Allowed("an integer >= 1", bad=(0, 2.5), good=(1, 1000)),
    "em.data": choice("EM_DATA"),
    "em.hv_estimator": choice("HV_ESTIMATORS"),
    "em.learning_rate": _interval("(0, 10]", [0.0, 11.0], [1e-4, 10.0]),
    "em.gradient_steps": Allowed("an integer >= 1", bad=(0, -5), good=(1, 50)),
    "em.tying": choice("EM_TYINGS"),
    "em.tie_l2": _interval("(0, 1e6]", [0.0, -1.0, 2e6, NAN], [1e-3, 1.0, 1e6]),
    "em.tie_steps": Allowed("an integer in [1, 1000]", bad=(0, 1001, 2.5), good=(1, 30, 1000)),
    "em.tie_lr": _interval("(0, 10]", [0.0, -1.0, 11.0], [0.1, 1.0, 10.0]),
    "em.refit_every": Allowed("an integer in [0, 100000] (0: once per epoch)", bad=(-1, 100_001, 2.5),
                              good=(0, 25, 100_000)),
    "em.hv_card": Allowed("2 or 3 (3 needs em.method=hard, em.tying=none, em.data=epoch or cumulative)",
                          bad=(1, 4, 2.5), good=(2, 3)),
    "em.hv2_rule": choice("HV2_RULES"),
    "em.hv2_init": choice("HV2_INITS"),
    "em.max_hidden": Allowed("1 or 2 (2 needs em.hv_card=2, em.method=hard, em.tying=none, em.data=epoch or "
                             "cumulative)", bad=(0, 3, 1.5), good=(1, 2)),
    # experiment
    "experiment.name": Allowed("a plain directory name: 1 to 100 letters, digits and `. _ - + = ,`, not "
                               "starting with `.` (no `/`, no `..`: it names the output directories)",
                               bad=("a/../../b", "..", ".hidden", "", "a/b", "x" * 101, 7),
                               good=("default", "detour_search", "alpha-2026.01", "x" * 100)),
    "experiment.n_seeds": Allowed("an integer >= 1", bad=(0, -1, 2.5), good=(1, 16384)),
    "experiment.seed": Allowed("an integer in [0, 2^31)", bad=(-1, 2**31, 1.5),
                               good=(0, 2**31 - 1)),
    "experiment.seed_start": Allowed("an integer in [0, 2^31 - experiment.n_seeds]",
                                     bad=(-1, 2**31, 1.5), good=(0, 4096)),
    "experiment.t_max": Allowed("an integer in [1, 100000]", bad=(0, 100_001), good=(1, 100_000)),
    "experiment.max_epochs": Allowed("an integer >= 1; with `em.data=cumulative` also `t_max * max_epochs` "
                                     "<= 1000000 (the per-seed EM buffer)", bad=(0,), good=(1, 10)),
    "experiment.stop": choice("STOP_RULES"),
    "experiment.epoch_tol": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "experiment.control": Allowed("`null` (= `no_fence` when `env.barrier=true` and `env.kind=detour`, else "
                                  "`none`) or one of `none`, `no_fence`", bad=("fence", ""),
                                  good=(None, "none", "no_fence")),
    "experiment.chunk_size": Allowed("an integer >= 0 (0 = all seeds at once)", bad=(-1, 1.5),
                                     good=(0, 256)),
    "experiment.precision": choice("PRECISIONS"),
    "experiment.shard": ANY_BOOL,
    "experiment.workers": Allowed("an integer in [0, 256] (0 = one per core)", bad=(-1, 257, 1.5),
                                  good=(0, 1, 2)),
    # phase1
    "phase1.steps": Allowed("an integer >= 10", bad=(9, 0, 100.5), good=(10, 20000)),
    "phase1.alpha_dep": _interval("(0, 1)", [0.0, 1.0], [1e-6, 0.5]),
    "phase1.alpha_c": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "phase1.min_gain": _interval("[0, 1]", [-0.1, 1.1], [0.0, 1.0]),
    "phase1.estimator": choice("PHASE1_ESTIMATORS"),
    "phase1.parents": choice("PHASE1_PARENTS"),
    "phase1.prior_count": _interval("[0, 1e9]; > 0 when `phase1.estimator=map`",
                                    [-1.0, 0.0, 2e9], [0.5, 1e9]),
    # output
    "output.trace_seeds": Allowed("an integer >= 0", bad=(-1, 0.5), good=(0, 64)),
    "output.figures": ANY_BOOL,
    "output.resume": ANY_BOOL,
    "output.dir": Allowed("a path, or `null`", checked="schema"),
    "output.progress": ANY_BOOL,
    "output.wait": ANY_BOOL,
}

# Meanings of fields that have no trailing comment in config.py (tests/test_config_docs.py checks
# that no entry here shadows a comment, so the source stays the reference).
MEANINGS: dict[str, str] = {
    "env.target": "centre of the target",
    "env.barrier_start": "first end of the barrier segment (the paper's fence: x = 4.5 from "
                         "y = 1.5 up to the top wall)",
    "env.barrier_end": "other end of the barrier segment",
    "experiment.max_epochs": "at most this many epochs of interaction (+ EM) per seed",
    "experiment.name": "name of the experiment; the run and sweep directories are "
                       "`outputs/<name>/<time>` and `multirun/<name>/<time>`",
    "experiment.n_seeds": "number of independent agents (seeds) run in lock-step",
    "em.max_iters": "at most this many E/M iterations after M-step 0",
}


# ----------------------------------------------------------------------------------------------
# Reading the schema


def groups() -> list[tuple[str, type]]:
    """``(group, dataclass)`` for every field of :class:`acslwl_jax.config.Config`, in order."""
    hints = {f.name: f for f in dataclasses.fields(config_lib.Config)}
    out = []
    for name, f in hints.items():
        t = f.type
        t = getattr(config_lib, t) if isinstance(t, str) else t
        out.append((name, t))
    return out


def _comments(source: str) -> dict[int, str]:
    out = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out[tok.start[0]] = tok.string.lstrip("#").strip()
    return out


def field_docs() -> dict[str, dict[str, Any]]:
    """``{"group.key": {"type", "default", "comment"}}`` for every key, in schema order."""
    source = inspect.getsource(config_lib)
    comments = _comments(source)
    classes = {n.name: n for n in ast.parse(source).body if isinstance(n, ast.ClassDef)}
    out: dict[str, dict[str, Any]] = {}
    for group, cls in groups():
        node = classes[cls.__name__]
        defaults = cls()
        for stmt in node.body:
            if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
                continue
            name = stmt.target.id
            comment = next((comments[i] for i in range(stmt.lineno, stmt.end_lineno + 1)
                            if i in comments), "")
            out[f"{group}.{name}"] = {"type": ast.unparse(stmt.annotation),
                                      "default": getattr(defaults, name), "comment": comment}
    return out


def group_docs() -> dict[str, str]:
    """``{group: first line of the dataclass docstring}``."""
    return {g: (inspect.getdoc(cls) or "").splitlines()[0] for g, cls in groups()}


def schema_keys() -> list[str]:
    """Every dotted key of the schema (from the dataclasses, independently of the source parse)."""
    return [f"{g}.{f.name}" for g, cls in groups() for f in dataclasses.fields(cls)]


# ----------------------------------------------------------------------------------------------
# Rendering


def fmt(value: Any) -> str:
    """A value as it is written in YAML / on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
    return str(value)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _studies() -> list[str]:
    import yaml

    lines = []
    for path in sorted((CONF / "sweep").glob("*.yaml")):
        text = path.read_text()
        data = yaml.safe_load(text) or {}
        params = ((data.get("hydra") or {}).get("sweeper") or {}).get("params") or {}
        comment = [ln.lstrip("#").strip() for ln in text.splitlines()
                   if ln.startswith("#") and not ln.startswith("# @package")]
        about = comment[0] if comment else ""
        n_jobs = 1
        grid = []
        for key, spec in params.items():
            n_jobs *= len(_split_sweep(str(spec)))
            grid.append(f"`{key}` = {_cell(str(spec))}")
        n_seeds = ((data.get("experiment") or {}).get("n_seeds"))
        lines.append(f"| `+sweep={path.stem}` | {_cell(about)} | {'; '.join(grid) or '-'} | "
                     f"{n_jobs if params else '-'} | {fmt(n_seeds) if n_seeds else '-'} |")
    return lines


def _distribution_text(spec: dict) -> str:
    if spec.get("type") == "categorical":
        return "{" + ", ".join(fmt(c) for c in spec.get("choices", [])) + "}"
    kind = spec.get("type")
    extra = "".join([", log" if spec.get("log") else "", f", step {fmt(spec['step'])}" if spec.get("step") else ""])
    return f"{kind} [{fmt(spec.get('low'))}, {fmt(spec.get('high'))}{extra}]"


def _searches() -> list[str]:
    """One row per study of ``acslwl-search`` (``conf/search/*.yaml``)."""
    import yaml

    lines = []
    for path in sorted((CONF / "search").glob("*.yaml")):
        text = path.read_text()
        data = yaml.safe_load(text) or {}
        comment = [ln.lstrip("#").strip() for ln in text.splitlines() if ln.startswith("#")]
        sampler = data.get("sampler") or {}
        objectives = ", ".join(f"{k} ({v[:3]})" for k, v in (data.get("objectives") or {}).items())
        space = "; ".join(f"`{k}` {_distribution_text(v)}" for k, v in (data.get("space") or {}).items())
        lines.append(f"| `search={path.stem}` | {_cell(comment[0] if comment else '')} | "
                     f"{sampler.get('name')} (seed {fmt(sampler.get('seed'))}) | {_cell(objectives)} | "
                     f"{_cell(space)} | {fmt(data.get('n_trials'))} | {fmt(data.get('seeds'))} |")
    return lines


def _split_sweep(spec: str) -> list[str]:
    """Items of a comma-separated sweep, commas inside brackets kept."""
    items, depth, cur = [], 0, ""
    for ch in spec:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    items.append(cur)
    return items


def render() -> str:
    """The whole of docs/configuration.md."""
    docs, heads = field_docs(), group_docs()
    out = [
        "# Configuration",
        "",
        "<!-- GENERATED by scripts/gen_config_docs.py from acslwl_jax/config.py and",
        "     acslwl_jax/conf/sweep/*.yaml, conf/search/*.yaml; do not edit by hand: run",
        "     `python3 scripts/gen_config_docs.py` (tests/test_config_docs.py checks it). -->",
        "",
        "Every key of `acslwl-run`, by group. Set one on the command line as `group.key=value`",
        "(`acslwl-run surprise.alpha=0.01 env.start=[1.0,10.0]`), sweep it with `-m` and a",
        "comma-separated list (`acslwl-run -m surprise.alpha=0.01,0.05`), or select a study with",
        "`+sweep=NAME` (below; `docs/sweeps.md`). The schema is `acslwl_jax/config.py`: Hydra",
        "rejects an unknown key or a value of the wrong type at composition, and `load_config`",
        "rejects a value outside the *allowed* column before anything compiles, with one line",
        "naming the key (exit status 2). Defaults follow `SPEC.md` (section numbers in the group",
        "headings).",
        "",
    ]
    for group, _ in groups():
        out += [f"## `{group}`", "", heads[group], "",
                "| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
        for key, d in docs.items():
            if not key.startswith(group + "."):
                continue
            meaning = d["comment"] or MEANINGS.get(key, "")
            allowed = ALLOWED.get(key, UNDOCUMENTED)
            note = " (type-checked by the schema)" if allowed.checked == "schema" else ""
            out.append(f"| `{key}` | `{_cell(d['type'])}` | `{_cell(fmt(d['default']))}` | "
                       f"{_cell(allowed.text)}{note} | {_cell(meaning)} |")
        out.append("")
    out += [
        "## Studies (`+sweep=NAME`)",
        "",
        "Files in `acslwl_jax/conf/sweep/` (linked as `sweeps/`). Each sets `experiment.name` and",
        "`hydra.sweeper.params`; run one with `acslwl-run -m +sweep=NAME`; any key above can be",
        "added on the command line (a swept key given on the command line replaces the study's",
        "values). `tiny` is a size preset, not a study: `acslwl-run -m \"+sweep=[alpha,tiny]\"`.",
        "",
        "| study | what | grid | jobs | n_seeds |",
        "|---|---|---|---|---|",
        *_studies(),
        "",
        "## Searches (`acslwl-search search=NAME`)",
        "",
        "Files in `acslwl_jax/conf/search/`: Optuna studies of `acslwl-search` (`docs/sweeps.md`, \"The",
        "design-space search\"). Each names its sampler, its objectives (`acslwl_jax/output/objective.py`:",
        "max = maximise, min = minimise) and its space (one Optuna distribution per configuration key",
        "above); every study key can be changed on the command line as `search.KEY=VALUE`, and any key",
        "above as on `acslwl-run`: `acslwl-search search=detour search.n_trials=8 em.max_iters=50`.",
        "",
        "| search | what | sampler | objectives | space | n_trials | seeds per trial |",
        "|---|---|---|---|---|---|---|",
        *_searches(),
        "",
        "## Hydra keys used by the engine",
        "",
        "| key | default | meaning |",
        "|---|---|---|",
        "| `hydra.run.dir` | `output.dir`, else `outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}` "
        "| directory of a single run (its log `acslwl-run.log` included) |",
        "| `hydra.sweep.dir` | `output.dir`, else `multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}` "
        "| directory of a sweep (one subdirectory per job); pass the same one again to resume it |",
        "| `hydra.output_subdir` | `null` | the job writes `.hydra/` itself, with its other files, so a "
        "skipped job's is never rewritten |",
        "| `hydra.job.name` | `acslwl-run` | the job's name (its log file) |",
        "| `hydra.sweep.subdir` | `${acslwl_dirname:${hydra.job.override_dirname}}` | one job's directory: "
        "its overrides as one path component (`/` in a value written `%2F`, `%` as `%25`), without "
        "`experiment.seed`, `experiment.name`, `experiment.chunk_size`, `experiment.workers`, `output.*` flags, "
        "`hydra.launcher.n_jobs`, `sweep` and `logger` |",
        "| `hydra/launcher` | `basic` | `joblib` (parallel jobs on one machine, "
        "`hydra.launcher.n_jobs`), `slurm` (a cluster preset, needs hydra-submitit-launcher) |",
        "| `hydra.callbacks.sweep.aggregate` | `true` | aggregate the sweep directory when the "
        "sweep ends (`aggregate.parquet`, figures) |",
        "| `hydra.callbacks.sweep.strict` | `true` | exit with status 2 when that aggregation "
        "fails |",
        "| `hydra.callbacks.sweep.figures` | `true` | draw the sweep's figures: `detection_rate_vs_<key>.png` "
        "(swept numeric keys), `related_sets_vs_<key>.png`, `claims.png`, `learning_curves.png` |",
        "| `hydra.callbacks.sweep.limit_threads` | `true` | joblib: cap each worker's BLAS/OpenMP "
        "threads at cpus // n_jobs |",
        "| `hydra.callbacks.mlflow.tracking_uri` | `null` | with `+logger=mlflow`: the MLflow store; null: "
        "`$MLFLOW_TRACKING_URI`, else MLflow's default local store in the working directory "
        "(docs/tracking.md) |",
        "| `hydra.callbacks.mlflow.experiment` | `null` | with `+logger=mlflow`: the MLflow experiment; null: "
        "`experiment.name` for a run, `<experiment.name>/<sweep dir name>` for a sweep |",
        "| `hydra.callbacks.mlflow.strict` | `true` | with `+logger=mlflow`: exit with status 2 when logging "
        "fails |",
        "",
    ]
    return "\n".join(out)


# ----------------------------------------------------------------------------------------------
# acslwl-run --help


def _option_notes(group: str) -> list[tuple[str, str]]:
    """``(option, first sentence of its leading comment)`` of a config group's YAML files."""
    import re

    out = []
    for path in sorted((CONF / group).glob("*.yaml")):
        block = []
        for ln in path.read_text().splitlines():
            if ln.startswith("# @package"):
                continue
            if not ln.startswith("#"):
                break
            block.append(ln.lstrip("#").strip())
        text = " ".join(block)
        match = re.search(r"(?<!\.)\.(?!\.)(\s|$)", text)
        out.append((path.stem, text[:match.start() + 1] if match else text))
    return out


def help_text(width: int = 100) -> str:
    """What ``acslwl-run --help`` prints: usage, the config groups with their options, and every key of
    the schema with its default and meaning (the field comments of ``acslwl_jax/config.py``, as in
    docs/configuration.md)."""
    import textwrap

    def wrap(text: str, indent: int, hang: int = 2) -> list[str]:
        return textwrap.wrap(text, width=width, initial_indent=" " * indent,
                             subsequent_indent=" " * (indent + hang))

    lines = ["acslwl-run: agents learning to detour (active causal structure learning with latent variables),",
             "thousands of seeds at once; writes a run directory (docs/outputs.md).", "",
             "usage: acslwl-run [KEY=VALUE ...] [+GROUP=OPTION ...]            one job",
             "       acslwl-run -m KEY=V1,V2 [KEY=...] [+sweep=NAME] [...]     a sweep: one job per combination",
             "",
             "Config groups:"]
    selections = [("variant", "a named variant of the model (one key changed and why: conf/variant/)"),
              ("sweep", "a named study (a grid; docs/sweeps.md); tiny: a size preset for any run or study"),
              ("logger", "track runs in MLflow (needs the [track] extra; docs/tracking.md)")]
    for group, about in selections:
        lines += wrap(f"+{group}=NAME  {about}", 2)
        for name, note in _option_notes(group):
            lines += wrap(f"{name:<14} {note}", 6, 15)
    lines += wrap("hydra/launcher=NAME  how a sweep's jobs run: basic (one after another, default), joblib "
                  "(hydra.launcher.n_jobs at once), slurm (a cluster preset)", 2)
    lines += ["", "Keys (KEY=VALUE; allowed ranges: docs/configuration.md):"]
    docs, heads = field_docs(), group_docs()
    for group, _ in groups():
        lines += ["", f"  {group}: {heads[group]}"]
        for key, d in docs.items():
            if key.startswith(group + "."):
                meaning = d["comment"] or MEANINGS.get(key, "")
                lines += wrap(f"{key} = {fmt(d['default'])}  {meaning}", 4)
    lines += ["", "Examples:",
              "  acslwl-run experiment.n_seeds=256 output.dir=runs/p02",
              "  acslwl-run experiment.n_seeds=256 agent.p=0.5 output.dir=runs/p05 +logger=mlflow",
              "  acslwl-compare runs/p02 runs/p05          the differences, with 95 % intervals and tests",
              "  acslwl-run -m surprise.alpha=0.01,0.05 hydra/launcher=joblib hydra.launcher.n_jobs=2",
              "",
              "Other commands: acslwl-aggregate DIR (a sweep's table), acslwl-compare DIR_A DIR_B,",
              "acslwl-search (the design-space search, docs/sweeps.md).",
              "Hydra's own options (--cfg job, --info, ...): acslwl-run --hydra-help."]
    return "\n".join(lines) + "\n"
