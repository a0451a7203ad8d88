"""Structured configuration: Hydra schemas for every group, and the validation pass.

Configuration enters the engine only through :func:`load_config`, which turns a Hydra/OmegaConf
``DictConfig`` (or a plain mapping, or nothing: the embedded defaults) into a validated
:class:`Config` of plain dataclasses *before anything is traced*. Every invalid value raises one
:class:`ConfigError` naming the key, the value and the allowed range.

The defaults follow ``SPEC.md`` (section numbers in the field comments). A variant that changes a
claim's outcome is a named configuration under ``conf/``, never a changed default here.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from acslwl_jax.errors import ConfigError  # noqa: F401  (defined in a leaf module, re-exported here)

ENV_KINDS = ("detour", "model_world")
WORLD_SWITCHES = ("least_likely", "blocked")
INITIAL_DDNS = ("paper", "learned", "file")
TEST_MODES = ("per_step", "pooled")
EM_METHODS = ("hard", "gradient")
EM_INITS = ("threshold", "sample")
CALIBRATIONS = ("none", "model_world")
EM_DATA = ("epoch", "cumulative", "posterior")
HV_ESTIMATORS = ("map", "mle")
EM_TYINGS = ("none", "shared", "hierarchical")
HV2_RULES = ("differs", "new_variable")  # em.hv2_rule (engine.epoch.HV2_RULES)
HV2_INITS = ("residual", "influenced")  # em.hv2_init (model.em_two.HV2_INITS)
MAX_NOISE = 10.0  # env.sensor_noise (bins) and env.actuator_noise (distance units): beyond this the signal is gone
MAX_HORIZON = 100  # agent.horizon: backups per fit (each about 5e5 multiply-adds per seed)
STOP_RULES = ("stable", "policy", "visited_tv", "max_change")
CONTROLS = ("none", "no_fence")
# em.data=cumulative keeps t_max * max_epochs transitions per seed (about 50 bytes each on device).
CUMULATIVE_MAX_TRANSITIONS = 1_000_000
MAX_WORKERS = 256  # experiment.workers: host threads per run
PHASE1_ESTIMATORS = ("mle", "map")
PHASE1_PARENTS = ("discovered", "paper", "union")
PRECISIONS = ("float32", "float64")
MAP_BOUNDS = ("skip", "clip")
# experiment.name is a component of the run and sweep directories (outputs/<name>/..., multirun/<name>/...).
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._+,=-]{0,99}")
# The number of spikes K is a static shape of every step (K swept-box tests per move), so a
# degenerate fence (a tiny env.spike_gap along a long barrier) would compile a huge program.
MAX_SPIKES = 1000


@dataclass
class EnvConfig:
    """The detour environment (SPEC §1)."""

    kind: str = "detour"  # detour | model_world (a world sampled from a known DDN, see docs/validity.md)
    width: float = 10.0  # arena x in [0, width]
    height: float = 15.0  # arena y in [0, height]
    target: list[float] = field(default_factory=lambda: [10.0, 7.5])
    start: list[float] = field(default_factory=lambda: [1.0, 7.5])  # agent centre at reset
    orientation: float = 0.0  # heading alpha (radians), constant
    agent_side: float = 0.75  # side of the axis-aligned agent square
    barrier: bool = True  # fence present (phase 2) or not (phase 1)
    barrier_start: list[float] = field(default_factory=lambda: [4.5, 1.5])
    barrier_end: list[float] = field(default_factory=lambda: [4.5, 15.0])
    spike_gap: float = 0.5  # distance between spike centres along the barrier
    spike_length: float = 0.5  # spike segment length, perpendicular to the barrier
    tactile_range: float = 2.0  # BT = 1 iff inf-norm distance to a spike centre <= this
    visual_range: float = 2.0  # TVF needs D <= this
    reach_radius: float = 0.5  # episode ends when D <= this
    map_bounds: str = "skip"  # skip (SPEC: a move leaving the arena is not carried out) | clip (variant)
    sensor_noise: float = 0.0  # SD of Gaussian noise on D and HA before discretisation, in bins (0 = the paper)
    actuator_noise: float = 0.0  # SD of Gaussian noise on each continuous action value (0 = the paper)
    patch: bool = False  # a second latent cause: forward steps shortened inside patch_box (invisible; off = the paper)
    patch_box: list[float] = field(default_factory=lambda: [0.5, 5.5, 3.0, 9.5])  # [x0, y0, x1, y1] of the patch
    patch_factor: float = 0.3  # share of a forward step carried out when the agent's centre starts in the patch


@dataclass
class WorldConfig:
    """The model world (env.kind=model_world): observations sampled from a known DDN."""

    effect: float = 0.0  # 0 = no latent, 1 = children fully switched when L = 1
    parents: list[str] = field(default_factory=lambda: ["BT", "D"])  # parents of the latent L
    children: list[str] = field(default_factory=lambda: ["BT", "D"])  # children of L
    latent_rate: float = 0.5  # P(L=1 | parents) in the parent cells where L is active
    switch: str = "least_likely"  # L=1 child columns: least_likely (prior's least likely outcome) | blocked


@dataclass
class AgentConfig:
    """The agent's initial DDN (SPEC §2)."""

    p: float = 0.2  # weight of SA vs SF in the HA transition (appendix)
    # The rest of the appendix prior's constants (the prior family; SPEC §2 values by default):
    l_left: float = 0.5  # L = P(BT'=0 | BT=1) for SA < 5 (a left step)
    l_straight: float = 0.6  # L for SA = 5
    l_right: float = 0.65  # L for SA > 5 (a right step)
    c_straight: float = 0.99  # C = P(BT'=0 | BT=0) for SA = 5
    c_aside: float = 0.95  # C for SA != 5
    d_up: float = 0.0  # P(D'=j+1 | D=j), taken from the "stay" mass (the appendix: 0)
    zero_mass: float = 0.0  # mass added to every zero cell of the prior's D and HA columns, then renormalised (SPEC §5)
    horizon: int = 1  # planning horizon H: the policy from H finite-horizon backups (1 = the paper's MEU, SPEC §5)
    gamma: float = 0.9  # discount of the backups when agent.horizon > 1 (SPEC §5; unused at horizon 1)
    initial_ddn: str = "paper"  # paper | learned (phase 1) | file (agent.cpt_file)
    cpt_file: str | None = None  # .npz with arrays cpt_D, cpt_HA, cpt_BT, cpt_TVF when initial_ddn=file


@dataclass
class UtilityConfig:
    """The utility function's weights (SPEC §2, eq:utility_function; the paper's values by default).

    U = depth D' + heading |HA'-5| + tvf TVF' - E if BT' = 0, else bump - E;
    E = 2 + energy_scale (sqrt(sf) + sqrt(|sa-5|)).
    """

    depth: float = -2.0  # utility per D' category
    heading: float = -1.0  # utility per unit of |HA' - 5|
    tvf: float = 10.0  # utility of the target in view (TVF' = 1)
    bump: float = -10.0  # base utility of every BT' = 1 outcome
    energy_scale: float = 0.1  # the 0.1 of E_SF = 1 + 0.1 sqrt(sf) and E_SA = 1 + 0.1 sqrt(|sa-5|)


@dataclass
class SurpriseConfig:
    """Surprise statistics and tests (SPEC §3, §4)."""

    alpha: float = 0.05  # level of the observation surprise test
    p_floor: float = 1e-12  # probabilities clipped to [p_floor, 1] before any log
    v_floor: float = 1e-12  # information dispersion floored here
    detect_threshold: float | None = None  # IP_HV threshold of a latent event; None = 1 - alpha/2
    test: str = "per_step"  # per_step | pooled
    min_rejections: int = 1  # per_step: rejections at latent events needed to relate a variable
    # model_world: the latent-event threshold and critical values are set by Monte Carlo under the
    # agent's own model (engine/calibration.py), so that the epoch false-detection rate is alpha.
    calibration: str = "none"  # none (thresholds from alpha, SPEC §4) | model_world (Monte Carlo, H0 = own model)
    calibration_seeds: int = 4096  # model_world calibration: seeds (one epoch each)


@dataclass
class EMConfig:
    """CPT estimation with the hidden variable (SPEC §5)."""

    method: str = "hard"  # hard (Algorithm 1) | gradient (optax, marginal likelihood)
    init: str = "threshold"  # threshold: HV_i = 1 iff IP_HV_i > 0.5 | sample: HV_i ~ Bernoulli(IP_HV_i)
    kappa: float = 1.0  # MAP blend weight of the prior
    update_hv0: bool = False  # re-estimate the HV = 0 slice of children CPTs too
    tol: float = 1e-6  # stop when the largest parameter change is below this
    max_iters: int = 100
    data: str = "cumulative"  # epoch | cumulative (all epochs' transitions) | posterior (counts join the prior)
    hv_estimator: str = "map"  # map: P(HV=1|pa) = (n_1 + kappa/2) / (n + kappa) | mle: n_1 / n
    learning_rate: float = 0.05  # gradient method: Adam step size
    gradient_steps: int = 200  # gradient method: optimiser steps
    tying: str = "none"  # none (paper: HV columns per action) | shared | hierarchical (SPEC §5; em.method=hard)
    tie_l2: float = 1.0  # shared/hierarchical: L2 weight of the shared HV offsets theta (SPEC §5)
    tie_steps: int = 30  # shared/hierarchical: L-BFGS iterations per M-step
    tie_lr: float = 1.0  # shared/hierarchical: L-BFGS step size along its direction (1 = the quasi-Newton step)
    refit_every: int = 0  # refit EM and rebuild the policy every K steps of an epoch with the HV (0: once per epoch)
    hv_card: int = 2  # cardinality of the hidden variable: 2 (the paper) | 3 (issue 24; em.method=hard, em.tying=none)
    max_hidden: int = 1  # hidden variables the agent may add: 1 (the paper) | 2 (issue 24; em.method=hard)
    hv2_rule: str = "differs"  # max_hidden=2: R2 adds HV2 when R2 != R1 | new_variable: R2 holds a variable R1 does not
    hv2_init: str = "residual"  # max_hidden=2: HV2 starts on the influenced rows HV1 leaves | influenced: on all


@dataclass
class ExperimentConfig:
    """The batch: seeds, epochs, chunks, precision (SPEC §6)."""

    name: str = "default"
    n_seeds: int = 1024
    seed: int = 0  # root PRNG seed; seed i's key is fold_in(PRNGKey(seed), i)
    seed_start: int = 0  # global index of the first seed: the run holds seeds [seed_start, seed_start + n_seeds)
    t_max: int = 100  # steps per epoch
    max_epochs: int = 10
    # SPEC §6 convergence between fits: stable (policy unchanged on the states visited in either of the
    # last two epochs AND visit-weighted TV over the columns visited in either epoch < epoch_tol) |
    # policy (the first part alone) | visited_tv (TV over columns visited in both epochs) | max_change
    stop: str = "stable"  # stable | policy | visited_tv | max_change (SPEC §6 convergence between fits)
    epoch_tol: float = 0.05  # stable / visited_tv / max_change: converged when the TV (or change) is below this
    control: str | None = None  # none | no_fence (the same seeds, no fence, one epoch); null = no_fence if env.barrier
    chunk_size: int = 0  # seeds per jitted call; 0 = all at once
    precision: str = "float32"  # float32 | float64
    shard: bool = False  # shard the seed axis over all local devices
    workers: int = 0  # host threads running parts of each chunk at once (both cores on CPU); 0 = one per core


@dataclass
class Phase1Config:
    """Causal discovery from random interaction (SPEC §6.1)."""

    steps: int = 20000  # random steps per seed
    alpha_dep: float = 0.01  # level of the G-test of dependence
    alpha_c: float = 0.05  # |C(X, Y)| above this orients an intratemporal edge
    min_gain: float = 0.02  # forward selection stops when the NormT gain is below this
    estimator: str = "map"  # mle | map
    parents: str = "discovered"  # discovered | paper (SF, SA, own value) | union (discovered + paper)
    prior_count: float = 1.0  # Dirichlet pseudo-count of MAP


@dataclass
class OutputConfig:
    """What a run writes."""

    trace_seeds: int = 8  # steps.parquet holds every step of the first trace_seeds seeds
    figures: bool = False  # write PNG figures next to the tables
    resume: bool = True  # a job whose DONE exists is skipped; with false it refuses to overwrite
    dir: str | None = None  # output directory; None = Hydra's run directory; in a sweep (-m): the sweep's directory
    progress: bool = True  # progress on stderr: a line per stage and while compiling, a bar (seed-epochs) per stage
    wait: bool = False  # a run directory in use by another run: wait for it (true) or exit 2 at once (false)


@dataclass
class Config:
    """The whole configuration (one Hydra job)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    utility: UtilityConfig = field(default_factory=UtilityConfig)
    surprise: SurpriseConfig = field(default_factory=SurpriseConfig)
    em: EMConfig = field(default_factory=EMConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    phase1: Phase1Config = field(default_factory=Phase1Config)
    output: OutputConfig = field(default_factory=OutputConfig)


def _first_set(*values: Any) -> Any:
    """The first argument that is not None (the ``acslwl_or`` resolver of conf/config.yaml)."""
    return next((v for v in values if v is not None), None)


#: Studies that left ``acslwl-run``'s sweeps: ``+sweep=NAME`` fails with this line instead.
MOVED_SWEEPS = {
    "detour_search": "the design-space search is no longer a sweep of acslwl-run: run acslwl-search "
                     "(conf/search/detour.yaml; the first search's settings: acslwl-search search=detour_tpe; "
                     "docs/sweeps.md, 'The design-space search')",
}


def moved_sweep(overrides) -> str | None:
    """The message for a ``sweep=`` / ``+sweep=`` selection (``[a,b]`` lists too) of a study in
    :data:`MOVED_SWEEPS`, else None."""
    for ov in overrides:
        key, _, value = str(ov).partition("=")
        if key.lstrip("+~") != "sweep":
            continue
        names = [v.strip() for v in value.strip().strip("[]").split(",")]
        for name in names:
            if name in MOVED_SWEEPS:
                return f"+sweep={name}: {MOVED_SWEEPS[name]}"
    return None


def register_configs() -> None:
    """Register the schema in Hydra's ConfigStore as ``config_schema`` (used by conf/config.yaml),
    the ``acslwl_or`` resolver (``hydra.run.dir`` is ``output.dir`` when it is set) and the
    ``acslwl_dirname`` resolver (``${acslwl_dirname:${hydra.job.override_dirname}}``, the default
    ``hydra.sweep.subdir``: the overrides as one path component,
    :func:`acslwl_jax.output.store.path_component`)."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from acslwl_jax.output.store import path_component

    ConfigStore.instance().store(name="config_schema", node=Config)
    OmegaConf.register_new_resolver("acslwl_or", _first_set, replace=True)
    OmegaConf.register_new_resolver("acslwl_dirname", path_component, replace=True)


# ----------------------------------------------------------------------------------------------
# Validation


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(key, value, allowed)


def _finite(key: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(key, value, "must be a number") from None
    _check(math.isfinite(v), key, value, "must be finite")
    return v


def _interval(key, value, lo, hi, lo_open=False, hi_open=False):
    v = _finite(key, value)
    lo_ok = v > lo if lo_open else v >= lo
    hi_ok = v < hi if hi_open else v <= hi
    text = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    _check(lo_ok and hi_ok, key, value, f"must be in {text}")
    return v


def _positive_int(key, value, minimum=1):
    _check(isinstance(value, int) and not isinstance(value, bool) and value >= minimum, key, value,
           f"must be an integer >= {minimum}")


def check_name(key: str, value: Any) -> None:
    """A configuration value used as a directory name (``experiment.name``): one plain path
    component (:data:`NAME_PATTERN`: no ``/``, no leading dot, so never ``..``), else ConfigError."""
    _check(isinstance(value, str) and NAME_PATTERN.fullmatch(value) is not None, key, value,
           "must be a plain directory name: 1 to 100 letters, digits and . _ - + = , not starting with "
           "'.' (no '/', no '..')")


def _choice(key, value, choices):
    _check(value in choices, key, value, f"must be one of {', '.join(choices)}")


def _point(key, value):
    _check(isinstance(value, list | tuple) and len(value) == 2, key, value, "must be a pair [x, y]")
    return tuple(_finite(f"{key}[{i}]", v) for i, v in enumerate(value))


def _validate_env(env: EnvConfig) -> None:
    _choice("env.kind", env.kind, ENV_KINDS)
    _choice("env.map_bounds", env.map_bounds, MAP_BOUNDS)
    _interval("env.sensor_noise", env.sensor_noise, 0.0, MAX_NOISE)
    _interval("env.actuator_noise", env.actuator_noise, 0.0, MAX_NOISE)
    _check(isinstance(env.patch_box, list | tuple) and len(env.patch_box) == 4, "env.patch_box", env.patch_box,
           "must be [x0, y0, x1, y1]")
    box = [_finite(f"env.patch_box[{i}]", v) for i, v in enumerate(env.patch_box)]
    _check(box[0] < box[2] and box[1] < box[3], "env.patch_box", list(box), "must have x0 < x1 and y0 < y1")
    _interval("env.patch_factor", env.patch_factor, 0.0, 1.0)
    w = _interval("env.width", env.width, 0.0, 1e6, lo_open=True)
    h = _interval("env.height", env.height, 0.0, 1e6, lo_open=True)
    side = _interval("env.agent_side", env.agent_side, 0.0, min(w, h), lo_open=True, hi_open=True)
    _finite("env.orientation", env.orientation)
    for key in ("tactile_range", "visual_range"):
        _interval(f"env.{key}", getattr(env, key), 0.0, 1e6)
    _interval("env.reach_radius", env.reach_radius, 0.0, math.hypot(w, h), lo_open=True)
    gap = _interval("env.spike_gap", env.spike_gap, 0.0, 1e6, lo_open=True)
    length = _interval("env.spike_length", env.spike_length, 0.0, 1e6)
    start, target = _point("env.start", env.start), _point("env.target", env.target)
    for key, (x, y) in (("env.start", start), ("env.target", target)):
        _check(0.0 <= x <= w and 0.0 <= y <= h, key, [x, y], f"must lie in the arena [0, {w}] x [0, {h}]")
    b0, b1 = _point("env.barrier_start", env.barrier_start), _point("env.barrier_end", env.barrier_end)
    vertical, horizontal = b0[0] == b1[0], b0[1] == b1[1]
    _check(vertical != horizontal, "env.barrier_end", list(b1),
           "the barrier must be a non-empty axis-aligned segment (same x or same y as env.barrier_start)")
    seg_len = abs(b1[1] - b0[1]) if vertical else abs(b1[0] - b0[0])
    _check(gap <= seg_len, "env.spike_gap", gap, f"must be in (0, {seg_len}] (the barrier's length)")
    if env.barrier:
        for key, (x, y) in (("env.barrier_start", b0), ("env.barrier_end", b1)):
            _check(0.0 <= x <= w and 0.0 <= y <= h, key, [x, y],
                   f"the fence must lie in the arena [0, {w}] x [0, {h}]")
        n_spikes = int(math.floor(seg_len / gap + 1e-9)) + 1  # as model.env.spike_geometry
        _check(n_spikes <= MAX_SPIKES, "env.spike_gap", gap,
               f"gives {n_spikes} spikes along a barrier of length {seg_len}; at most {MAX_SPIKES} "
               f"(env.spike_gap >= {seg_len / (MAX_SPIKES - 1):.4g})")
        r = side / 2.0
        # The agent is inside the fence when its square overlaps a spike's Minkowski box.
        for key, (x, y) in (("env.start", start), ("env.target", target)):
            along, across = (y, x) if vertical else (x, y)
            lo, hi = sorted((b0[1], b1[1]) if vertical else (b0[0], b1[0]))
            line = b0[0] if vertical else b0[1]
            inside = (lo - r < along < hi + r) and abs(across - line) < length / 2 + r
            _check(not inside, key, [x, y], "must not overlap the fence (agent square against the spikes)")


def _validate(cfg: Config) -> None:
    _validate_env(cfg.env)
    world = cfg.world
    _interval("world.effect", world.effect, 0.0, 1.0)
    _interval("world.latent_rate", world.latent_rate, 0.0, 1.0)
    _choice("world.switch", world.switch, WORLD_SWITCHES)
    names = ("D", "HA", "BT", "TVF")
    for key in ("parents", "children"):
        values = list(getattr(world, key))
        _check(all(v in names for v in values) and len(set(values)) == len(values), f"world.{key}",
               values, "must be distinct names among D, HA, BT, TVF")
    _check(len(world.children) > 0 or world.effect == 0.0, "world.children", list(world.children),
           "must name at least one variable when world.effect > 0")

    agent = cfg.agent
    _interval("agent.p", agent.p, 0.0, 1.0)
    for key in ("l_left", "l_straight", "l_right", "c_straight", "c_aside"):
        _interval(f"agent.{key}", getattr(agent, key), 0.0, 1.0)
    _interval("agent.d_up", agent.d_up, 0.0, 1.0 / 3.0)
    _interval("agent.zero_mass", agent.zero_mass, 0.0, 1.0)
    _check(agent.zero_mass == 0.0 or agent.initial_ddn == "paper", "agent.zero_mass", agent.zero_mass,
           "smooths the paper prior: must be 0 unless agent.initial_ddn=paper")
    _check(isinstance(agent.horizon, int) and not isinstance(agent.horizon, bool)
           and 1 <= agent.horizon <= MAX_HORIZON, "agent.horizon", agent.horizon,
           f"must be an integer in [1, {MAX_HORIZON}]")
    _interval("agent.gamma", agent.gamma, 0.0, 1.0)

    u = cfg.utility
    _interval("utility.depth", u.depth, -100.0, 0.0)
    _interval("utility.heading", u.heading, -100.0, 0.0)
    _interval("utility.tvf", u.tvf, 0.0, 100.0)
    _interval("utility.bump", u.bump, -100.0, 100.0)
    _interval("utility.energy_scale", u.energy_scale, 0.0, 10.0)
    _choice("agent.initial_ddn", agent.initial_ddn, INITIAL_DDNS)
    _check(agent.initial_ddn != "file" or bool(agent.cpt_file), "agent.cpt_file", agent.cpt_file,
           "must be a path to an .npz file when agent.initial_ddn=file")

    s = cfg.surprise
    _interval("surprise.alpha", s.alpha, 0.0, 1.0, lo_open=True, hi_open=True)
    _interval("surprise.p_floor", s.p_floor, 0.0, 1e-3, lo_open=True)
    _interval("surprise.v_floor", s.v_floor, 0.0, 1e-3, lo_open=True)
    if s.detect_threshold is not None:
        _interval("surprise.detect_threshold", s.detect_threshold, 0.5, 1.0, hi_open=True)
    _choice("surprise.test", s.test, TEST_MODES)
    _positive_int("surprise.min_rejections", s.min_rejections)
    _choice("surprise.calibration", s.calibration, CALIBRATIONS)
    _positive_int("surprise.calibration_seeds", s.calibration_seeds, minimum=32)
    _check(s.calibration == "none" or agent.initial_ddn != "learned", "surprise.calibration", s.calibration,
           "model_world needs one initial DDN for all seeds (agent.initial_ddn=paper or file, not learned)")

    em = cfg.em
    _choice("em.method", em.method, EM_METHODS)
    _choice("em.init", em.init, EM_INITS)
    _choice("em.data", em.data, EM_DATA)
    _choice("em.hv_estimator", em.hv_estimator, HV_ESTIMATORS)
    _interval("em.kappa", em.kappa, 0.0, 1e9)
    _interval("em.tol", em.tol, 0.0, 1.0, lo_open=True)
    _positive_int("em.max_iters", em.max_iters)
    _interval("em.learning_rate", em.learning_rate, 0.0, 10.0, lo_open=True)
    _positive_int("em.gradient_steps", em.gradient_steps)
    _choice("em.tying", em.tying, EM_TYINGS)
    _check(em.tying == "none" or em.method == "hard", "em.tying", em.tying,
           "needs em.method=hard (hard weighted EM is the outer loop of a tied fit)")
    _interval("em.tie_l2", em.tie_l2, 0.0, 1e6, lo_open=True)
    _check(isinstance(em.tie_steps, int) and not isinstance(em.tie_steps, bool) and 1 <= em.tie_steps <= 1000,
           "em.tie_steps", em.tie_steps, "must be an integer in [1, 1000]")
    _interval("em.tie_lr", em.tie_lr, 0.0, 10.0, lo_open=True)
    _check(isinstance(em.hv_card, int) and not isinstance(em.hv_card, bool) and em.hv_card in (2, 3),
           "em.hv_card", em.hv_card, "must be 2 (the paper's binary HV) or 3")
    _check(em.hv_card == 2 or (em.method == "hard" and em.tying == "none" and em.data != "posterior"),
           "em.hv_card", em.hv_card,
           "3 needs em.method=hard, em.tying=none and em.data=epoch or cumulative (the K-valued EM builds these)")
    _check(isinstance(em.max_hidden, int) and not isinstance(em.max_hidden, bool) and em.max_hidden in (1, 2),
           "em.max_hidden", em.max_hidden, "must be 1 (the paper's one HV) or 2")
    _check(em.max_hidden == 1 or (em.hv_card == 2 and em.method == "hard" and em.tying == "none"
                                  and em.data != "posterior"),
           "em.max_hidden", em.max_hidden,
           "2 needs em.hv_card=2, em.method=hard, em.tying=none and em.data=epoch or cumulative "
           "(the two-HV EM builds these)")
    _choice("em.hv2_rule", em.hv2_rule, HV2_RULES)
    _choice("em.hv2_init", em.hv2_init, HV2_INITS)
    _check(isinstance(em.refit_every, int) and not isinstance(em.refit_every, bool) and 0 <= em.refit_every <= 100_000,
           "em.refit_every", em.refit_every, "must be an integer in [0, 100000] (0: once per epoch)")

    ex = cfg.experiment
    check_name("experiment.name", ex.name)
    _positive_int("experiment.n_seeds", ex.n_seeds)
    _check(isinstance(ex.seed, int) and 0 <= ex.seed < 2**31, "experiment.seed", ex.seed,
           "must be an integer in [0, 2^31)")
    _check(isinstance(ex.seed_start, int) and not isinstance(ex.seed_start, bool)
           and 0 <= ex.seed_start <= 2**31 - ex.n_seeds, "experiment.seed_start", ex.seed_start,
           "must be an integer in [0, 2^31 - experiment.n_seeds]")
    _positive_int("experiment.t_max", ex.t_max)
    _check(ex.t_max <= 100_000, "experiment.t_max", ex.t_max, "must be <= 100000")
    _positive_int("experiment.max_epochs", ex.max_epochs)
    _interval("experiment.epoch_tol", ex.epoch_tol, 0.0, 1.0)
    _choice("experiment.stop", ex.stop, STOP_RULES)
    if ex.control is not None:
        _choice("experiment.control", ex.control, CONTROLS)
    if em.data == "cumulative":
        _check(ex.t_max * ex.max_epochs <= CUMULATIVE_MAX_TRANSITIONS, "experiment.max_epochs", ex.max_epochs,
               f"with em.data=cumulative, experiment.t_max * experiment.max_epochs must be <= "
               f"{CUMULATIVE_MAX_TRANSITIONS} (the per-seed EM buffer); use em.data=posterior for longer runs")
    _positive_int("experiment.chunk_size", ex.chunk_size, minimum=0)
    _positive_int("experiment.workers", ex.workers, minimum=0)
    _check(ex.workers <= MAX_WORKERS, "experiment.workers", ex.workers,
           f"must be an integer in [0, {MAX_WORKERS}] (0 = one per core)")
    _choice("experiment.precision", ex.precision, PRECISIONS)

    p1 = cfg.phase1
    _positive_int("phase1.steps", p1.steps, minimum=10)
    _interval("phase1.alpha_dep", p1.alpha_dep, 0.0, 1.0, lo_open=True, hi_open=True)
    _interval("phase1.alpha_c", p1.alpha_c, 0.0, 1.0)
    _interval("phase1.min_gain", p1.min_gain, 0.0, 1.0)
    _choice("phase1.estimator", p1.estimator, PHASE1_ESTIMATORS)
    _choice("phase1.parents", p1.parents, PHASE1_PARENTS)
    _interval("phase1.prior_count", p1.prior_count, 0.0, 1e9)
    _check(p1.estimator == "mle" or p1.prior_count > 0, "phase1.prior_count", p1.prior_count,
           "must be > 0 when phase1.estimator=map")

    out = cfg.output
    _positive_int("output.trace_seeds", out.trace_seeds, minimum=0)


_TYPE_TEXT = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def _typed(key: str, value: Any, tp: Any) -> Any:
    """``value`` checked against the schema type ``tp`` and converted as the CLI's OmegaConf schema
    converts it (an integer for a float field becomes a float; a tuple a list). A bool is not an
    integer or a number here (Python's ``True == 1``), a string is not a number: the same values the
    CLI rejects are rejected here, with one ConfigError naming the key."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        tp = args[0]
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(key, value, f"must be a list of {_PLURAL[item]} (got {type(value).__name__})")
        return [_typed(f"{key}[{i}]", v, item) for i, v in enumerate(value)]
    is_bool = isinstance(value, bool) or getattr(getattr(value, "dtype", None), "kind", "") == "b"  # numpy's too
    if tp is bool:
        ok = is_bool
    elif tp is int:
        ok = isinstance(value, numbers.Integral) and not is_bool
    elif tp is float:
        ok = isinstance(value, numbers.Real) and not is_bool
    else:
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(key, value, f"must be {_TYPE_TEXT.get(tp, tp.__name__)} (got {type(value).__name__})")
    return tp(value) if tp in (bool, int, float) else value


def type_error(key: str, value: Any) -> ConfigError | None:
    """The ConfigError :func:`load_config` gives ``value`` at the dotted ``key`` for its type (e.g.
    ``experiment.seed``, ``env.target[1]``), or None when the key is unknown or the type is right.
    The CLI reports Hydra's type errors with it, so that ``acslwl-run experiment.seed=true`` and
    ``run(config={"experiment": {"seed": True}})`` give the same line."""
    match = re.fullmatch(r"([\w.]+?)(?:\[(\d+)\])?", key)
    if match is None:
        return None
    node: Any = Config
    *groups, leaf = match.group(1).split(".")
    for part in groups:
        hints = typing.get_type_hints(node) if dataclasses.is_dataclass(node) else {}
        node = hints.get(part)
        if node is None or not dataclasses.is_dataclass(node):
            return None
    tp = typing.get_type_hints(node).get(leaf) if dataclasses.is_dataclass(node) else None
    if tp is None or dataclasses.is_dataclass(tp):
        return None
    if match.group(2) is not None:
        if typing.get_origin(tp) is not list:
            return None
        (tp,) = typing.get_args(tp)
    try:
        _typed(key, value, tp)
    except ConfigError as err:
        return err
    return None


def _build(schema: type, data: Mapping[str, Any], prefix: str) -> Any:
    """Instantiate ``schema`` from a nested mapping; unknown keys and values of the wrong type
    (:func:`_typed`) are errors."""
    fields = {f.name: f for f in dataclasses.fields(schema)}
    hints = typing.get_type_hints(schema)
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            import difflib

            close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.75)
            hint = f"did you mean {prefix}{close[0]}? " if close else ""
            raise ConfigError(f"{prefix}{key}", value, f"unknown key; {hint}allowed: {', '.join(fields)}")
        sub = hints[key]
        if dataclasses.is_dataclass(sub):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{prefix}{key}", value, "must be a group of keys")
            kwargs[key] = _build(sub, value, f"{prefix}{key}.")
        else:
            kwargs[key] = _typed(f"{prefix}{key}", value, sub)
    return schema(**kwargs)


def load_config(cfg: Any = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Validate a configuration and return it as a :class:`Config`.

    Args:
      cfg: a Hydra ``DictConfig``, a nested mapping, a :class:`Config`, or None (the defaults).
      overrides: optional flat mapping of dotted keys (``{"experiment.n_seeds": 64}``) applied on top.

    Returns:
      the validated configuration.

    Raises:
      ConfigError: naming the first invalid key, its value and the allowed range.
    """
    if cfg is None:
        data: dict[str, Any] = {}
    elif isinstance(cfg, Config):
        data = dataclasses.asdict(cfg)
    else:
        try:
            from omegaconf import DictConfig, OmegaConf

            if isinstance(cfg, DictConfig):
                cfg = OmegaConf.to_container(cfg, resolve=True)
        except ImportError:  # pragma: no cover - omegaconf is a dependency
            pass
        data = dict(cfg)
    data = {k: v for k, v in data.items() if k != "hydra" and k != "sweep"}
    if isinstance(data.get("search"), Mapping) and set(data["search"]) <= {"n_trials"}:
        # The retired search.n_trials of the hydra-optuna-sweeper (run.json of older runs holds it).
        data.pop("search")
    for dotted, value in (overrides or {}).items():
        node = data
        *path, leaf = dotted.split(".")
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    config = _build(Config, data, "")
    _validate(config)
    return config


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain nested dict of a configuration (for run.json)."""
    return dataclasses.asdict(cfg)


def control_mode(cfg: Config) -> str:
    """The resolved ``experiment.control``: null means ``no_fence`` for the detour world with the
    fence (claim 0 needs it) and ``none`` otherwise (no fence to remove, or the model world)."""
    if cfg.experiment.control is not None:
        return cfg.experiment.control
    return "no_fence" if (cfg.env.barrier and cfg.env.kind == "detour") else "none"


def detect_threshold(cfg: SurpriseConfig) -> float:
    """The IP_HV threshold of a latent event: the configured value or 1 - alpha/2 (SPEC §4)."""
    return 1.0 - cfg.alpha / 2.0 if cfg.detect_threshold is None else float(cfg.detect_threshold)


#: Keys whose ``null`` means a value computed from other keys, the suffix of the column that holds
#: that value (:func:`effective_values`; ``acslwl_jax.load_sweep`` adds ``<key>_effective``).
EFFECTIVE_SUFFIX = "_effective"


def effective_values(cfg: Config) -> dict[str, Any]:
    """The value each defaulted (``null``-able) key takes in the run, by dotted key.

    ``surprise.detect_threshold`` (null: 1 - alpha/2, :func:`detect_threshold`) and
    ``experiment.control`` (null: ``no_fence`` with the fence in the detour world, else ``none``,
    :func:`control_mode`). ``agent.cpt_file`` and ``output.dir`` are left out: their null means
    "not used" / "Hydra's directory", not a value of the model.
    """
    return {"surprise.detect_threshold": detect_threshold(cfg.surprise),
            "experiment.control": control_mode(cfg)}


# ----------------------------------------------------------------------------------------------
# Names on the command line: "did you mean ...?"

#: Hydra config groups of the embedded ``conf/`` selected with ``+GROUP=OPTION`` (or ``GROUP=OPTION``).
CONFIG_GROUPS = ("variant", "sweep", "logger", "hydra/launcher")


def schema_keys() -> list[str]:
    """Every dotted key of the schema (``env.kind``, ..., ``output.wait``), in schema order."""
    out = []
    for group in dataclasses.fields(Config):
        cls = group.type if dataclasses.is_dataclass(group.type) else globals()[group.type]
        out += [f"{group.name}.{f.name}" for f in dataclasses.fields(cls)]
    return out


def group_options() -> dict[str, list[str]]:
    """``{group: [option, ...]}`` of :data:`CONFIG_GROUPS`: the YAML files of the embedded ``conf/``
    (``hydra/launcher`` also lists Hydra's ``basic`` and the plugins' ``joblib``)."""
    import pathlib

    conf = pathlib.Path(__file__).resolve().parent / "conf"
    out = {}
    for group in CONFIG_GROUPS:
        names = sorted(p.stem for p in (conf / group).glob("*.yaml"))
        if group == "hydra/launcher":
            names = sorted({"basic", "joblib", "submitit_local", "submitit_slurm", *names})
        out[group] = names
    return out


def suggest(override: str) -> str | None:
    """The closest known name for the key or group of one command-line override that Hydra or the
    schema does not know (``surprise.alpah=0.1`` -> ``surprise.alpha``, ``+varient=clip`` ->
    ``+variant=clip``, ``+variant=clipp`` -> ``+variant=clip``), by ``difflib`` similarity; None when
    the name is known or nothing is close. ``hydra.*`` keys are left to Hydra."""
    import difflib

    text = override.strip()
    plus = "++" if text.startswith("++") else "+" if text.startswith("+") else ""
    key, eq, value = text.lstrip("+~").partition("=")
    if not key or key.startswith("hydra.") or key == "hydra":
        return None
    groups = group_options()
    if key in groups:
        options = groups[key]
        if value in options or not eq or "," in value or value.startswith("["):
            return None
        close = difflib.get_close_matches(value, options, n=1)
        return f"{plus}{key}={close[0]}" if close else None
    if "." in key:
        keys = schema_keys()
        if key in keys:
            return None
        close = difflib.get_close_matches(key, keys, n=1)
        return close[0] if close else None
    top = [f.name for f in dataclasses.fields(Config)]
    if key in top:
        return None
    close = difflib.get_close_matches(key, list(groups), n=1)
    if close:
        return f"{plus or '+'}{close[0]}={value}" if eq else f"{plus or '+'}{close[0]}"
    close = difflib.get_close_matches(key, top, n=1)
    return close[0] if close else None


def suggestions(overrides) -> list[str]:
    """``"did you mean X?"`` texts for the overrides :func:`suggest` finds a closer name for."""
    out = []
    for ov in overrides:
        close = suggest(str(ov))
        if close:
            out.append(f"did you mean {close} (for {str(ov).partition('=')[0]})?")
    return out
