"""A design-space study of ``acslwl-search``: its definition, its Optuna storage and its tables.

A study is defined by a YAML file (``acslwl_jax/conf/search/NAME.yaml``, or any ``.yaml`` path) with
these keys, each overridable on the command line as ``search.KEY=VALUE`` (Hydra's override grammar)::

    name: detour_search        # the Optuna study name; the default directory is multirun/<name>
    dir: null                  # the study directory (trials/<number>/, results.*); null: multirun/<name>
    storage: null              # the JournalStorage file; null: <dir>/journal.log
    n_trials: 64               # the study is done when this many distinct configurations finished
    seeds: 512                 # experiment.n_seeds of every trial
    workers: 1                 # processes that run trials at once (each its own process)
    max_failed: 3              # an invocation stops after this many failed trials
    sampler: {name: nsga2, seed: 25, population_size: 16}   # tpe | nsga2 | random
    objectives: {claims_held: maximize, false_detection: minimize}   # output/objective.py
    overrides: [surprise.calibration_seeds=2048]           # base configuration of every trial
    space:                     # configuration key -> Optuna distribution
      agent.p: {type: float, low: 0.1, high: 0.9}
      em.kappa: {type: float, low: 0.1, high: 10.0, log: true}
      em.max_iters: {type: int, low: 10, high: 100, step: 10}
      surprise.test: {type: categorical, choices: [per_step, pooled]}
    points: {paper: {agent.p: 0.2}}   # named points (a subset of the space's keys)
    enqueue: [paper]           # points evaluated first (once each; again when its trials all failed)

Every key is validated here (:func:`load_definition`, :func:`check_space`), before the lock, the
storage or anything compiled, with one :class:`~acslwl_jax.errors.ConfigError` line naming the key
(``search.space.agent.p.high``). A trial's configuration is the embedded defaults composed with the
base overrides (the YAML's ``overrides``, then the command line's), ``experiment.n_seeds = seeds``
and the trial's parameters (:func:`trial_config`). The storage is Optuna's ``JournalStorage`` with a
file backend (:func:`journal_storage`), which several processes may append to at once; the driver
(``acslwl_jax/search.py``) adds the lock that allows one invocation at a time. Nothing here prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

from acslwl_jax.config import Config, ConfigError, config_to_dict, load_config
from acslwl_jax.output import objective as objectives_lib
from acslwl_jax.output import store

CONF = pathlib.Path(__file__).resolve().parent / "conf" / "search"
KEYS = ("name", "dir", "storage", "n_trials", "seeds", "workers", "max_failed", "sampler", "objectives",
        "overrides", "space", "points", "enqueue")
SAMPLERS = ("tpe", "nsga2", "random")
#: Sampler options beyond ``name`` and ``seed``, with their defaults, per sampler.
SAMPLER_OPTIONS = {"tpe": {"n_startup_trials": 10, "multivariate": False},
                   "nsga2": {"population_size": 50}, "random": {}}
DISTRIBUTION_KEYS = {"float": ("type", "low", "high", "log", "step"), "int": ("type", "low", "high", "log", "step"),
                     "categorical": ("type", "choices")}
#: Base-configuration keys a study sets itself (refused in its ``overrides``).
OWN_KEYS = {"experiment.n_seeds": "the seeds of a trial are search.seeds",
            "output.dir": "a trial's directory is <search.dir>/trials/<number>"}
MAX_WORKERS = 64
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclasses.dataclass(frozen=True)
class Definition:
    """A validated study definition (the module docstring's keys; paths absolute)."""

    name: str
    source: str  # the YAML file
    dir: pathlib.Path
    storage: pathlib.Path
    n_trials: int
    seeds: int
    workers: int
    max_failed: int
    sampler: dict
    objectives: dict  # name -> direction, in order
    overrides: tuple  # base overrides: the YAML's, then the command line's
    space: dict  # configuration key -> distribution spec
    points: dict
    enqueue: tuple

    @property
    def objective_names(self) -> list[str]:
        return list(self.objectives)

    @property
    def directions(self) -> list[str]:
        return list(self.objectives.values())

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dir"], d["storage"] = str(self.dir), str(self.storage)
        d["overrides"], d["enqueue"] = list(self.overrides), list(self.enqueue)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> Definition:
        d = dict(d)
        d["dir"], d["storage"] = pathlib.Path(d["dir"]), pathlib.Path(d["storage"])
        d["overrides"], d["enqueue"] = tuple(d["overrides"]), tuple(d["enqueue"])
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# The command line: search selection, search.* overrides, base overrides


def split_overrides(args: Sequence[str]) -> tuple[str | None, list[str], list[str]]:
    """``(selection, search overrides, base overrides)`` of a command line: ``search=NAME`` selects
    the definition, ``search.KEY=VALUE`` (and ``~search.KEY``) change it, the rest configure the base."""
    selection, search, base = None, [], []
    for a in args:
        key = a.split("=", 1)[0].lstrip("~+")
        if key == "search":
            if "=" not in a or a.startswith("~"):
                raise ConfigError("search", a, "select a study with search=NAME (a file of conf/search/) or "
                                               "search=PATH.yaml")
            selection = a.split("=", 1)[1]
        elif key.startswith("search."):
            search.append(a)
        else:
            base.append(a)
    return selection, search, base


def definition_path(selection: str | None) -> pathlib.Path:
    """The YAML file of ``search=NAME`` (``conf/search/NAME.yaml``) or ``search=PATH.yaml``."""
    names = sorted(p.stem for p in CONF.glob("*.yaml"))
    selection = selection or "detour"
    if selection.endswith((".yaml", ".yml")) or os.sep in selection:
        path = pathlib.Path(selection).expanduser()
        if not path.is_file():
            raise ConfigError("search", selection, "no such file")
        return path.resolve()
    path = CONF / f"{selection}.yaml"
    if not path.is_file():
        raise ConfigError("search", selection, f"must be one of {', '.join(names)} (acslwl_jax/conf/search/) "
                                               "or a path to a .yaml file")
    return path


def _apply(data: dict, override: str) -> None:
    """One ``search.KEY=VALUE`` override on the raw definition (``search.space.<config key>`` and
    ``search.points.<name>.<config key>`` keep the dotted configuration key whole)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        ov = OverridesParser.create().parse_overrides([override])[0]
    except HydraException as err:
        raise ConfigError("search", override, f"not an override: {str(err).splitlines()[0]}") from None
    if ov.is_sweep_override():
        raise ConfigError(ov.key_or_group, override, "a study is not swept: give one value")
    path = ov.key_or_group.split(".")[1:]
    if path[0] in ("space",) and len(path) > 1:
        path = [path[0], ".".join(path[1:])]
    elif path[0] == "points" and len(path) > 2:
        path = [path[0], path[1], ".".join(path[2:])]
    node = data
    for part in path[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    if ov.is_delete():
        node.pop(path[-1], None)
    else:
        node[path[-1]] = _plain(ov.value())


def _plain(value):
    """Hydra's override values as plain Python (its lists and dicts are subclasses)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def load_definition(selection: str | None = None, search_overrides: Sequence[str] = (),
                    base_overrides: Sequence[str] = (), cwd: os.PathLike | None = None) -> Definition:
    """Read, override and validate a study definition (module docstring).

    Args:
      selection: ``NAME`` of ``conf/search/NAME.yaml`` or a ``.yaml`` path (None: ``detour``).
      search_overrides: ``search.KEY=VALUE`` strings.
      base_overrides: the command line's base-configuration overrides (after the YAML's).
      cwd: what relative ``dir`` / ``storage`` paths are relative to (default: the working directory).

    Raises:
      ConfigError: one line naming the first invalid ``search.*`` key.
    """
    import yaml

    path = definition_path(selection)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError("search", str(path), f"cannot be read as YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError("search", str(path), "must hold a mapping of study keys")
    for ov in search_overrides:
        _apply(data, ov)
    return validate(data, str(path), base_overrides, cwd)


def _int(key: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum and \
        (maximum is None or value <= maximum)
    if not ok:
        rng = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
        raise ConfigError(key, value, f"must be {rng}")
    return value


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(float(value)):
        raise ConfigError(key, value, "must be a finite number")
    return value


def _bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(key, value, "must be true or false")
    return value


def config_keys() -> set[str]:
    """Every dotted key of the run configuration (the leaves of :class:`~acslwl_jax.config.Config`)."""
    return set(store.flatten(config_to_dict(Config())))


def validate(data: Mapping, source: str, base_overrides: Sequence[str] = (), cwd: os.PathLike | None = None
             ) -> Definition:
    """The :class:`Definition` of a raw mapping (see :func:`load_definition`)."""
    for key in data:
        if key not in KEYS:
            raise ConfigError(f"search.{key}", data[key], f"unknown key; allowed: {', '.join(KEYS)}")
    name = data.get("name")
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise ConfigError("search.name", name, "must be a name of letters, digits, '_', '.', '-' (no '..')")
    cwd = pathlib.Path(cwd or os.getcwd())
    paths = {}
    for key in ("dir", "storage"):
        value = data.get(key)
        if value is not None and (not isinstance(value, str) or not value or "://" in value):
            raise ConfigError(f"search.{key}", value, "must be a file-system path (the study is an Optuna "
                                                      "JournalStorage file) or null")
        paths[key] = value
    study_dir = (cwd / (paths["dir"] or f"multirun/{name}")).expanduser().resolve()
    storage = (cwd / paths["storage"]).expanduser().resolve() if paths["storage"] else study_dir / "journal.log"
    if storage.is_dir():
        raise ConfigError("search.storage", str(storage), "is a directory; name the journal file")
    n_trials = _int("search.n_trials", data.get("n_trials"), 1)
    seeds = _int("search.seeds", data.get("seeds"), 1)
    workers = _int("search.workers", data.get("workers", 1), 1, MAX_WORKERS)
    max_failed = _int("search.max_failed", data.get("max_failed", 3), 1)
    sampler = _sampler(data.get("sampler"))
    objectives = _objectives(data.get("objectives"))
    overrides = _overrides(data.get("overrides", []), base_overrides)
    space = _space(data.get("space"))
    for key in space:
        for ov in overrides:
            if _override_key(ov) == key:
                raise ConfigError(key, ov, "is searched by the study (search.space); remove it from the overrides "
                                           "or from the space")
    points, enqueue = _points(data.get("points", {}), data.get("enqueue", []), space)
    return Definition(name, source, study_dir, storage, n_trials, seeds, workers, max_failed, sampler, objectives,
                      tuple(overrides), space, points, tuple(enqueue))


def _sampler(raw: Any) -> dict:
    if not isinstance(raw, Mapping):
        raise ConfigError("search.sampler", raw, f"must be a mapping with name ({', '.join(SAMPLERS)}) and seed")
    name = raw.get("name")
    if name not in SAMPLERS:
        raise ConfigError("search.sampler.name", name, f"must be one of {', '.join(SAMPLERS)}")
    options = SAMPLER_OPTIONS[name]
    out = {"name": name, "seed": raw.get("seed"), **options}
    if out["seed"] is not None:
        _int("search.sampler.seed", out["seed"], 0, 2**31 - 1)
    for key, value in raw.items():
        if key in ("name", "seed"):
            continue
        if key not in options:
            others = [s for s, o in SAMPLER_OPTIONS.items() if key in o]
            allowed = f"only for sampler {', '.join(others)}" if others else "unknown sampler option"
            raise ConfigError(f"search.sampler.{key}", value, f"{allowed}; {name} takes: "
                                                              f"{', '.join(['seed', *options]) }")
        out[key] = value
    if name == "tpe":
        _int("search.sampler.n_startup_trials", out["n_startup_trials"], 0)
        _bool("search.sampler.multivariate", out["multivariate"])
    if name == "nsga2":
        _int("search.sampler.population_size", out["population_size"], 2)
    return out


def _objectives(raw: Any) -> dict:
    names = list(objectives_lib.OBJECTIVES)
    if isinstance(raw, str):
        raw = [raw]
    if isinstance(raw, list):
        raw = {n: None for n in raw} if all(isinstance(n, str) for n in raw) and len(set(raw)) == len(raw) else raw
    if not isinstance(raw, Mapping) or not raw:
        raise ConfigError("search.objectives", raw, f"must map one or more of {', '.join(names)} to their "
                                                    "direction (maximize | minimize)")
    out = {}
    for name, direction in raw.items():
        if name not in objectives_lib.OBJECTIVES:
            raise ConfigError(f"search.objectives.{name}", direction, f"unknown objective; allowed: {', '.join(names)}")
        want = objectives_lib.OBJECTIVES[name].direction
        if direction is not None and direction != want:
            raise ConfigError(f"search.objectives.{name}", direction,
                              f"must be {want} ({objectives_lib.OBJECTIVES[name].about})")
        out[name] = want
    return out


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("~+")


def _overrides(raw: Any, extra: Sequence[str]) -> list[str]:
    if not isinstance(raw, list) or not all(isinstance(o, str) for o in raw):
        raise ConfigError("search.overrides", raw, "must be a list of key=value strings")
    out = list(raw) + [str(o) for o in extra]
    for ov in out:
        key = _override_key(ov)
        if key in OWN_KEYS:
            raise ConfigError(key, ov, f"is set by the study: {OWN_KEYS[key]}")
        if key.startswith("hydra.") or key == "hydra" or ov.startswith("-"):
            raise ConfigError(key, ov, "acslwl-search takes configuration overrides only (no hydra.* keys, no "
                                       "flags such as -m)")
    return out


def _space(raw: Any) -> dict:
    if not isinstance(raw, Mapping) or not raw:
        raise ConfigError("search.space", raw, "must map one or more configuration keys to a distribution")
    known = config_keys()
    out = {}
    for key, spec in raw.items():
        where = f"search.space.{key}"
        if key not in known:
            raise ConfigError(where, spec, "unknown configuration key (the keys of docs/configuration.md, "
                                           "e.g. agent.p, em.kappa)")
        distribution(key, spec)  # raises on a bad spec
        out[key] = dict(spec)
    return out


def distribution(key: str, spec: Any):
    """The Optuna distribution of one ``space`` entry (``{type: float|int|categorical, ...}``).

    Raises:
      ConfigError: naming ``search.space.<key>[.field]``.
    """
    import optuna

    where = f"search.space.{key}"
    if not isinstance(spec, Mapping) or spec.get("type") not in DISTRIBUTION_KEYS:
        raise ConfigError(f"{where}.type", None if not isinstance(spec, Mapping) else spec.get("type"),
                          "must be one of float, int, categorical ({type: float, low: 0.1, high: 0.9})")
    kind = spec["type"]
    for field in spec:
        if field not in DISTRIBUTION_KEYS[kind]:
            raise ConfigError(f"{where}.{field}", spec[field],
                              f"unknown field of a {kind} distribution; allowed: {', '.join(DISTRIBUTION_KEYS[kind])}")
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise ConfigError(f"{where}.choices", choices, "must be a non-empty list")
        for c in choices:
            if not (c is None or isinstance(c, bool | int | str) or (isinstance(c, float) and math.isfinite(c))):
                raise ConfigError(f"{where}.choices", c, "each choice must be a number, a string, a boolean or null")
        if len({json.dumps(c) for c in choices}) != len(choices):
            raise ConfigError(f"{where}.choices", choices, "must be distinct")
        return optuna.distributions.CategoricalDistribution(choices)
    for field in ("low", "high"):
        if field not in spec:
            raise ConfigError(f"{where}.{field}", None, f"is required for a {kind} distribution")
        if kind == "int":
            _int(f"{where}.{field}", spec[field], -(2**62))
        else:
            _number(f"{where}.{field}", spec[field])
    log = _bool(f"{where}.log", spec.get("log", False))
    step = spec.get("step")
    if step is not None:
        if kind == "int":
            _int(f"{where}.step", step, 1)
        elif _number(f"{where}.step", step) <= 0:
            raise ConfigError(f"{where}.step", step, "must be > 0")
    low, high = spec["low"], spec["high"]
    if low > high:
        raise ConfigError(f"{where}.high", high, f"must be >= low ({low})")
    if log and low <= 0:
        raise ConfigError(f"{where}.low", low, "must be > 0 with log: true")
    if log and step is not None and (kind == "float" or step != 1):
        raise ConfigError(f"{where}.step", step, "cannot be combined with log: true" +
                          (" (an int distribution with log takes step 1)" if kind == "int" else ""))
    try:
        if kind == "int":
            return optuna.distributions.IntDistribution(int(low), int(high), log=log, step=1 if step is None else step)
        return optuna.distributions.FloatDistribution(float(low), float(high), log=log,
                                                      step=None if step is None else float(step))
    except ValueError as err:  # pragma: no cover - the checks above cover Optuna's
        raise ConfigError(where, dict(spec), str(err)) from None


def distributions(defn: Definition) -> dict:
    """``{configuration key: Optuna distribution}`` of the study's space."""
    return {key: distribution(key, spec) for key, spec in defn.space.items()}


def _points(raw_points: Any, raw_enqueue: Any, space: Mapping) -> tuple[dict, list[str]]:
    if not isinstance(raw_points, Mapping):
        raise ConfigError("search.points", raw_points, "must map point names to {configuration key: value}")
    dists = {key: distribution(key, spec) for key, spec in space.items()}
    points = {}
    for name, params in raw_points.items():
        if not isinstance(params, Mapping):
            raise ConfigError(f"search.points.{name}", params, "must map configuration keys to values")
        for key, value in params.items():
            if key not in dists:
                raise ConfigError(f"search.points.{name}.{key}", value, "is not a key of search.space")
            if not _contains(dists[key], value):
                raise ConfigError(f"search.points.{name}.{key}", value, f"is outside search.space.{key}")
        points[str(name)] = dict(params)
    if isinstance(raw_enqueue, str):
        raw_enqueue = [raw_enqueue]
    if not isinstance(raw_enqueue, list):
        raise ConfigError("search.enqueue", raw_enqueue, "must be a list of names of search.points")
    for name in raw_enqueue:
        if name not in points:
            raise ConfigError("search.enqueue", name, f"is not a point; points: {', '.join(points) or 'none'}")
    return points, list(raw_enqueue)


def _contains(dist, value) -> bool:
    import optuna

    if isinstance(dist, optuna.distributions.CategoricalDistribution):
        return any(value == c and type(value) is type(c) for c in dist.choices) or \
            (isinstance(value, int | float) and not isinstance(value, bool) and
             any(not isinstance(c, bool) and isinstance(c, int | float) and float(c) == float(value)
                 for c in dist.choices))
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    if isinstance(dist, optuna.distributions.IntDistribution) and float(value) != int(value):
        return False
    return dist._contains(dist.to_internal_repr(value))


# ----------------------------------------------------------------------------------------------
# Trial configurations


def trial_config(defn: Definition, base: Mapping, params: Mapping[str, Any]) -> Config:
    """The validated configuration of one trial: ``base`` (the composed base, a nested dict),
    ``experiment.n_seeds = seeds`` and the trial's ``params`` (``{dotted key: value}``)."""
    return load_config(base, overrides={**params, "experiment.n_seeds": defn.seeds})


def trial_overrides(defn: Definition, params: Mapping[str, Any]) -> list[str]:
    """The overrides that reproduce a trial with ``acslwl-run`` (recorded in its ``run.json``)."""
    return [*defn.overrides, f"experiment.n_seeds={defn.seeds}", *(f"{k}={_fmt(v)}" for k, v in params.items())]


def _fmt(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def check_space(defn: Definition, base: Mapping) -> None:
    """Every bound and choice of the space, and every point, gives a valid trial configuration (alone,
    on the base), so a range outside a key's allowed values fails here, before anything runs.

    Raises:
      ConfigError: naming ``search.space.<key>`` (or ``search.points.<name>``) and the key it breaks.
    """
    try:
        trial_config(defn, base, {})
    except ConfigError as err:
        raise ConfigError(err.key, err.value, f"{err.allowed} (the study's base configuration)") from None
    for key, spec in defn.space.items():
        values = spec["choices"] if spec["type"] == "categorical" else [spec["low"], spec["high"]]
        for v in values:
            try:
                trial_config(defn, base, {key: v})
            except ConfigError as err:
                raise ConfigError(f"search.space.{key}", v, f"gives an invalid configuration: {err}") from None
    for name, params in defn.points.items():
        try:
            trial_config(defn, base, params)
        except ConfigError as err:
            raise ConfigError(f"search.points.{name}", params, f"gives an invalid configuration: {err}") from None


# ----------------------------------------------------------------------------------------------
# Storage and sampler


def journal_storage(path: os.PathLike):
    """Optuna's ``JournalStorage`` on the journal file ``path`` (a file backend: several processes may
    append at once; Optuna serialises the appends with a lock file beside it)."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    return JournalStorage(JournalFileBackend(str(path)))


def repair_journal(path: os.PathLike, stale_after_s: float = 2.0) -> list[str]:
    """Undo what a writer killed in the middle of a write left in a journal; call it only where no
    live process of the study writes (under the study lock).

    * Optuna's lock of the journal (the symlink ``<journal>.lock``) that is older than
      ``stale_after_s`` (a write holds it for milliseconds) is removed; Optuna itself would wait 30 s
      before forcing it.
    * A last record without its newline (a torn write) is cut off: no reader has applied it (Optuna
      reads only whole lines), and the next record appended would otherwise be glued to it and lost
      (measured with optuna 5.1: the append then raises inside Optuna, the record never reads back).

    Returns:
      one text per repair.
    """
    import time

    path = pathlib.Path(path)
    notes = []
    lock = path.with_name(path.name + ".lock")
    try:
        age = time.time() - os.lstat(lock).st_mtime
    except FileNotFoundError:
        age = None
    if age is not None and age > stale_after_s:
        os.unlink(lock)
        notes.append(f"removed the journal lock {lock.name} of a killed writer ({age:.0f} s old)")
    if path.is_file() and path.stat().st_size:
        with open(path, "rb+") as fh:
            size = fh.seek(0, os.SEEK_END)
            fh.seek(size - 1)
            if fh.read(1) != b"\n":
                keep, block = 0, 1 << 16
                pos = size
                while pos > 0:
                    start = max(0, pos - block)
                    fh.seek(start)
                    chunk = fh.read(pos - start)
                    i = chunk.rfind(b"\n")
                    if i >= 0:
                        keep = start + i + 1
                        break
                    pos = start
                fh.truncate(keep)
                fh.flush()
                os.fsync(fh.fileno())
                notes.append(f"cut a torn last record ({size - keep} bytes) of a killed writer from {path.name}")
    return notes


def make_sampler(defn: Definition, n_existing: int = 0, worker: int = 0):
    """The study's sampler for one worker of one invocation.

    Its seed is ``SeedSequence([sampler.seed, n_existing, worker])``: reproducible for a given history
    (``n_existing`` trials in the study when the invocation started), and different for each worker
    and each resumption, so that a resumed or parallel search never replays the same random points.
    ``sampler.seed: null`` gives an unseeded sampler.
    """
    import numpy as np
    import optuna

    s = defn.sampler
    seed = None
    if s["seed"] is not None:
        seed = int(np.random.SeedSequence([s["seed"], n_existing, worker]).generate_state(1)[0] % 2**31)
    if s["name"] == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=s["n_startup_trials"],
                                          multivariate=s["multivariate"])
    if s["name"] == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed, population_size=s["population_size"])
    return optuna.samplers.RandomSampler(seed=seed)


def load_study(path: os.PathLike, name: str | None = None):
    """An ``acslwl-search`` study from its directory (``DIR/journal.log``) or its journal file.

    Args:
      path: the study directory or the journal file.
      name: the study name; None: the storage's only study.

    Returns:
      the ``optuna.Study`` (``study.trials``, ``study.best_trials`` (the Pareto front),
      ``study.trials_dataframe()``).

    Raises:
      FileNotFoundError: no journal there; ValueError: several studies and no ``name``.
    """
    import optuna

    p = pathlib.Path(path)
    journal = p / "journal.log" if p.is_dir() else p
    if not journal.is_file():
        raise FileNotFoundError(f"no study journal at {journal}")
    storage = journal_storage(journal)
    if name is None:
        names = [s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)]
        if len(names) != 1:
            raise ValueError(f"{journal} holds the studies {names}: name one")
        name = names[0]
    return optuna.load_study(study_name=name, storage=storage)


# ----------------------------------------------------------------------------------------------
# Tables


def results_table(study, objective_names: Sequence[str]) -> Any:
    """One row per trial: ``trial``, ``state``, the objectives (by name), ``pareto`` (on the front),
    the parameters (by configuration key), ``claim<id>_verdict``, ``run_dir`` (relative to the study
    directory; the ``job`` of :func:`acslwl_jax.load_sweep` on it), ``duplicate_of`` (a repeated
    configuration, answered from that trial's run), ``point`` (an enqueued point), ``config_hash``,
    ``wall_s`` and ``error``."""
    import optuna
    import pandas as pd

    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    front = {t.number for t in study.best_trials} if complete else set()
    params = sorted({k for t in trials for k in t.params})
    rows = []
    for t in trials:
        a = t.user_attrs
        values = list(t.values) if t.values is not None else [None] * len(objective_names)
        row = {"trial": t.number, "state": t.state.name}
        row.update(dict(zip(objective_names, values, strict=False)))
        row["pareto"] = t.number in front and "duplicate_of" not in a
        row.update({k: t.params.get(k) for k in params})
        for cid, verdict in sorted((a.get("claims") or {}).items(), key=lambda kv: int(kv[0])):
            row[f"claim{cid}_verdict"] = verdict
        row.update({"run_dir": a.get("run_dir"), "duplicate_of": a.get("duplicate_of"), "point": a.get("point"),
                    "config_hash": a.get("config_hash"), "wall_s": a.get("wall_s"), "error": a.get("error")})
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        df["duplicate_of"] = pd.array(df["duplicate_of"].tolist(), dtype="Int64")
    for col in df.columns:  # a categorical of mixed types (0.99, "x") as text, so parquet can hold it
        if df[col].dtype == object and len({type(v) for v in df[col] if v is not None}) > 1:
            df[col] = [None if v is None else str(v) for v in df[col]]
    return df


def write_tables(study, defn: Definition) -> tuple[dict[str, pathlib.Path], Any]:
    """``results.parquet``, ``results.csv`` (:func:`results_table`) and ``pareto.csv`` (its rows on
    the Pareto front, ``study.best_trials`` without repeats) in the study directory, atomically.

    Returns:
      ``({"results", "csv", "pareto"}: paths, the Pareto rows as a DataFrame)``.
    """
    df = results_table(study, defn.objective_names)
    out = {"results": defn.dir / "results.parquet", "csv": defn.dir / "results.csv", "pareto": defn.dir / "pareto.csv"}
    store.write_parquet(df, out["results"])
    store.atomic_write_bytes(out["csv"], df.to_csv(index=False).encode())
    front = df[df["pareto"]] if "pareto" in df else df.iloc[0:0]
    store.atomic_write_bytes(out["pareto"], front.to_csv(index=False).encode())
    return out, front
