"""The one translation of a validated :class:`~acslwl_jax.config.Config` into what the code below runs.

Every phase gets its inputs here, once: static data (shapes, code selection; hashable, fixed before
tracing) and numeric pytrees (traced). No module under ``model/``, ``engine/`` or ``output/`` sees a
``Config``; they receive these values.

==========================  =====================================================================
:func:`env_params`          the detour world (``env.*``), :class:`~acslwl_jax.model.env.EnvParams`
:func:`phase2_static`       phase 2 shapes and code paths, :class:`~acslwl_jax.engine.epoch.Static`
:func:`phase2_params`       phase 2 numbers (rollout, EM, epoch_tol, world), ``PhaseParams``
:func:`world_params`        the model world (``world.*``, ``agent.p``), ``WorldParams``
:func:`batch`               the host loop (seeds, root seed, chunks, shards, traces), ``BatchSpec``
:func:`phase1_static`       phase 1 shapes and its barrier-free world (``env.*`` incl. ``map_bounds``)
:func:`phase1_hyper`        phase 1 numbers (``phase1.alpha_dep``, ``alpha_c``, ``min_gain``, ...)
:func:`phase1_settings`     what the phase-1 report records (plain values)
:func:`arena`               figure geometry (``env.*``), :class:`~acslwl_jax.output.plots.Arena`
:func:`detect_threshold`    the IP_HV threshold of a latent event (SPEC §4)
:func:`paper_prior`         the ``paper`` initial DDN (``agent.*``: :func:`prior_constants`)
:func:`utility_weights`     the utility weights (``utility.*``; static)
:func:`load_prior_file`     the ``file`` initial DDN (``agent.cpt_file``), checked before compiling
:func:`read_prior_arrays`   its arrays (NumPy), every zip and ``.npy`` header checked before reading
==========================  =====================================================================
"""

from __future__ import annotations

import pathlib

import jax.numpy as jnp
import numpy as np

from acslwl_jax import config as config_lib
from acslwl_jax.config import Config, ConfigError
from acslwl_jax.engine import epoch, rollout
from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.engine.worlds import model_world
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import discovery, em, utility
from acslwl_jax.model import env as env_lib
from acslwl_jax.output.plots import Arena

__all__ = ["arena", "batch", "detect_threshold", "env_kwargs", "env_params", "load_prior_file", "paper_prior",
           "phase1_hyper", "phase1_settings", "phase1_static", "phase2_inputs", "phase2_params",
           "phase2_static", "prior_constants", "read_prior_arrays", "utility_weights", "world_params"]


def detect_threshold(cfg: Config) -> float:
    """The IP_HV threshold of a latent event: ``surprise.detect_threshold`` or ``1 - alpha/2`` (SPEC §4)."""
    return config_lib.detect_threshold(cfg.surprise)


def prior_constants(cfg: Config) -> ddn_lib.PriorConstants:
    """The appendix prior's constants of a configuration (``agent.*``, SPEC §2)."""
    a = cfg.agent
    return ddn_lib.PriorConstants(p=a.p, l_left=a.l_left, l_straight=a.l_straight, l_right=a.l_right,
                                  c_straight=a.c_straight, c_aside=a.c_aside, d_up=a.d_up,
                                  zero_mass=a.zero_mass)


def utility_weights(cfg: Config) -> utility.Utility:
    """The utility weights of a configuration (``utility.*``, SPEC §2); static data."""
    u = cfg.utility
    return utility.Utility(depth=u.depth, heading=u.heading, tvf=u.tvf, bump=u.bump,
                           energy_scale=u.energy_scale)


def paper_prior(cfg: Config) -> ddn_lib.DDN:
    """The configured paper-family prior DDN (``agent.*``): the ``paper`` initial DDN and the model
    world's base."""
    return ddn_lib.paper_prior(prior_constants(cfg))


def env_kwargs(cfg: Config, barrier: bool | None = None) -> dict:
    """Keyword arguments of :func:`~acslwl_jax.model.env.make_env_params` for ``env.*`` (plain floats
    and tuples, hashable once made a tuple of items); ``barrier`` overrides ``env.barrier``."""
    e = cfg.env
    return dict(
        width=float(e.width), height=float(e.height), target=tuple(map(float, e.target)),
        start=tuple(map(float, e.start)), orientation=float(e.orientation),
        agent_side=float(e.agent_side), barrier=bool(e.barrier if barrier is None else barrier),
        barrier_start=tuple(map(float, e.barrier_start)), barrier_end=tuple(map(float, e.barrier_end)),
        spike_gap=float(e.spike_gap), spike_length=float(e.spike_length),
        tactile_range=float(e.tactile_range), visual_range=float(e.visual_range),
        reach_radius=float(e.reach_radius), map_bounds=str(e.map_bounds),
    )


def env_params(cfg: Config, barrier: bool | None = None) -> env_lib.EnvParams:
    """The configured detour world (SPEC §1); ``barrier=False`` gives phase 1's barrier-free world."""
    return env_lib.make_env_params(**env_kwargs(cfg, barrier))


def phase2_static(cfg: Config) -> epoch.Static:
    """Phase 2's static part: steps, epochs, test mode, EM code path, environment kind."""
    return epoch.Static(
        t_max=cfg.experiment.t_max, max_epochs=cfg.experiment.max_epochs, test=cfg.surprise.test,
        min_rejections=cfg.surprise.min_rejections, em_method=cfg.em.method, em_init=cfg.em.init,
        em_max_iters=cfg.em.max_iters, em_update_hv0=cfg.em.update_hv0, em_data=cfg.em.data,
        em_steps=cfg.em.gradient_steps, em_learning_rate=cfg.em.learning_rate,
        env_kind=cfg.env.kind, em_hv_estimator=cfg.em.hv_estimator, stop=cfg.experiment.stop,
        em_tying=cfg.em.tying, em_tie_steps=cfg.em.tie_steps, horizon=cfg.agent.horizon,
        sensor_noise=float(cfg.env.sensor_noise), actuator_noise=float(cfg.env.actuator_noise),
        refit_every=cfg.em.refit_every,
        patch_box=tuple(map(float, cfg.env.patch_box)) if cfg.env.patch else None,
        patch_factor=float(cfg.env.patch_factor) if cfg.env.patch else 1.0,
        max_hidden=int(cfg.em.max_hidden), hv2_rule=str(cfg.em.hv2_rule), hv2_init=str(cfg.em.hv2_init),
    )


def world_params(cfg: Config, env: env_lib.EnvParams | None = None) -> model_world.WorldParams:
    """The model world (``world.*`` on the configured paper prior; start observation from ``env``)."""
    w = cfg.world
    return model_world.make_world_params(paper_prior(cfg), parents=w.parents, children=w.children,
                                   effect=w.effect, latent_rate=w.latent_rate, switch=w.switch,
                                   env_params=env_params(cfg) if env is None else env)


def phase2_params(cfg: Config) -> epoch.PhaseParams:
    """Phase 2's numeric pytree: rollout (world, floors, alpha, threshold), EM (kappa, tol, the tying's
    tie_l2 and tie_lr), epoch_tol, world, the planning discount ``agent.gamma``."""
    s = cfg.surprise
    rp = rollout.make_rollout_params(env_params(cfg), s.p_floor, s.v_floor, s.alpha, detect_threshold(cfg),
                                     utility_weights(cfg))
    f = lambda v: jnp.asarray(v, float)  # noqa: E731
    return epoch.PhaseParams(
        rp, em.EMParams(f(cfg.em.kappa), f(cfg.em.tol), f(cfg.em.tie_l2), f(cfg.em.tie_lr)),
        f(cfg.experiment.epoch_tol), world_params(cfg, env=rp.env), f(cfg.agent.gamma))


def control_params(cfg: Config, phase_params: epoch.PhaseParams) -> epoch.PhaseParams | None:
    """The no-fence control's parameters (``experiment.control``, claim 0 of SPEC §7), or None.

    ``phase_params`` (calibration already applied) with the world's fence removed
    (``env.barrier = false``); everything else, floors and thresholds included, is the run's.
    ``experiment.control = null`` means ``no_fence`` for the detour world with the fence and
    ``none`` otherwise (:func:`acslwl_jax.config.control_mode`).
    """
    from acslwl_jax.config import control_mode

    if control_mode(cfg) != "no_fence":
        return None
    return phase_params._replace(rollout=phase_params.rollout._replace(env=env_params(cfg, barrier=False)))


def batch(cfg: Config) -> BatchSpec:
    """The host loop of both phases (``experiment.n_seeds/seed/seed_start/chunk_size/shard/workers``,
    ``output.trace_seeds``); ``experiment.workers = 0`` becomes the number of cores this process may use."""
    ex = cfg.experiment
    return BatchSpec(n_seeds=int(ex.n_seeds), seed=int(ex.seed), seed_start=int(ex.seed_start),
                     chunk_size=int(ex.chunk_size),
                     shard=bool(ex.shard), trace_seeds=int(cfg.output.trace_seeds),
                     workers=int(ex.workers) or usable_cores())


def usable_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask where the OS has one)."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def phase2_inputs(cfg: Config) -> tuple[epoch.Static, epoch.PhaseParams, BatchSpec]:
    """``(phase2_static, phase2_params, batch)`` of a configuration, the positional inputs of
    :func:`~acslwl_jax.engine.experiment.run_phase2`."""
    return phase2_static(cfg), phase2_params(cfg), batch(cfg)


def phase1_static(cfg: Config) -> discovery.Static:
    """Phase 1's static part: steps, episode length, estimator and the configured world with the
    fence removed (``env.barrier`` forced off, SPEC §6.1; every other ``env`` key, ``map_bounds``
    included, as configured)."""
    return discovery.Static(steps=int(cfg.phase1.steps), t_max=int(cfg.experiment.t_max),
                            estimator=str(cfg.phase1.estimator),
                            env=tuple(env_kwargs(cfg, barrier=False).items()),
                            parents=str(cfg.phase1.parents))


def phase1_hyper(cfg: Config) -> discovery.Hyper:
    """Phase 1's numeric pytree (``phase1.alpha_dep``, ``alpha_c``, ``min_gain``, ``prior_count``)."""
    p1 = cfg.phase1
    dtype = jnp.result_type(float)
    return discovery.Hyper(*(jnp.asarray(v, dtype) for v in
                             (p1.alpha_dep, p1.alpha_c, p1.min_gain, p1.prior_count)))


def phase1_settings(cfg: Config) -> dict:
    """The settings a phase-1 report records (plain values; see :mod:`acslwl_jax.output.phase1`)."""
    p1 = cfg.phase1
    return {"steps": int(p1.steps), "t_max": int(cfg.experiment.t_max), "estimator": str(p1.estimator),
            "parents": str(p1.parents),
            "prior_count": float(p1.prior_count), "alpha_dep": float(p1.alpha_dep),
            "alpha_c": float(p1.alpha_c), "min_gain": float(p1.min_gain)}


def arena(cfg: Config) -> Arena:
    """The geometry a trajectory figure draws (arena, fence, start, target, reach radius)."""
    e = cfg.env
    return Arena(width=float(e.width), height=float(e.height), target=tuple(map(float, e.target)),
                 start=tuple(map(float, e.start)), agent_side=float(e.agent_side), barrier=bool(e.barrier),
                 barrier_start=tuple(map(float, e.barrier_start)),
                 barrier_end=tuple(map(float, e.barrier_end)), spike_gap=float(e.spike_gap),
                 spike_length=float(e.spike_length), reach_radius=float(e.reach_radius))


#: The largest ``agent.cpt_file`` read: four arrays of at most 11 x 11 x 5 x 11 x 2 numbers fit in a few
#: hundred KiB, even uncompressed in float64.
CPT_FILE_MAX_BYTES = 64 * 2**20
_NPY_HEADER_MAX = 65536  # numpy's own limit on an .npy header


def _npy_header(fh, key: str, path: str, arr_name: str):
    """``(shape, fortran_order, dtype)`` of an ``.npy`` stream, read without reading its data."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fh, max_header_size=_NPY_HEADER_MAX)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(fh, max_header_size=_NPY_HEADER_MAX)
    raise ConfigError(key, path, f"{arr_name} is an .npy of format version {version}; versions 1.0 and 2.0 "
                                 "are read")


def read_prior_arrays(path: str) -> dict[str, np.ndarray]:
    """The CPT arrays of an ``agent.cpt_file`` (NumPy), every header checked before any array is read.

    The file must be a zip archive (an ``.npz``) of at most :data:`CPT_FILE_MAX_BYTES`; each
    ``cpt_X.npy`` member must declare (zip directory) no more bytes than its expected array, and its
    ``.npy`` header a numeric dtype and the shape ``T_X[x_next, x_prev, sf, sa]`` (or with the HV
    axis), with a data size matching the member's; only then is the member read (exactly that many
    bytes, then to its end, so that the zip CRC is checked). No pickle is ever loaded.

    Returns:
      ``{"cpt_D", "cpt_HA", "cpt_BT", "cpt_TVF"}``: float64 arrays with the HV axis
      (``T_X[x_next, x_prev, sf, sa, h]``), every entry a probability and every column summing to 1.

    Raises:
      ConfigError: naming ``agent.cpt_file`` (one line) for a missing, oversized, non-zip or
        unreadable file, a missing array, a wrong header (dtype, shape, declared size) or values.
    """
    import zipfile

    key = "agent.cpt_file"
    p = pathlib.Path(path)
    if not p.is_file():
        raise ConfigError(key, path, "must be an existing .npz file")
    size = p.stat().st_size
    if size > CPT_FILE_MAX_BYTES:
        raise ConfigError(key, path, f"is {size} bytes; a CPT file (four small arrays) has at most "
                                     f"{CPT_FILE_MAX_BYTES} bytes")
    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
    except OSError as err:
        raise ConfigError(key, path, f"cannot be read ({err.strerror})") from None
    if head not in (b"PK\x03\x04", b"PK\x05\x06"):
        raise ConfigError(key, path, f"is not an .npz file (not a zip archive: it starts with {head!r})")
    names = [f"cpt_{name}" for name in ("D", "HA", "BT", "TVF")]
    prior = ddn_lib.paper_prior()
    arrays = {}
    try:
        with zipfile.ZipFile(p) as zf:
            members = {info.filename: info for info in zf.infolist()}
            for arr_name, ref in zip(names, prior.cpts, strict=True):
                info = members.get(f"{arr_name}.npy")
                if info is None:
                    raise ConfigError(key, path, f"must contain the array {arr_name}")
                shapes = (tuple(ref.shape[:-1]), tuple(ref.shape))
                limit = _NPY_HEADER_MAX + int(np.prod(ref.shape)) * 16
                if info.file_size > limit:  # a zip bomb declares its size here: refused unread
                    raise ConfigError(key, path, f"{arr_name} declares {info.file_size} bytes; an array of shape "
                                                 f"{shapes[0]} has at most {limit}")
                with zf.open(info) as fh:
                    shape, fortran, dtype = _npy_header(fh, key, path, arr_name)
                    if dtype.hasobject:
                        raise ConfigError(key, path, f"{arr_name} holds an object array; every cpt_* must be a "
                                                     "numeric array")
                    if dtype.kind not in "biuf" or dtype.subdtype is not None:
                        raise ConfigError(key, path, f"{arr_name} must be a numeric array, got dtype {dtype}")
                    if tuple(shape) not in shapes:
                        raise ConfigError(key, path, f"{arr_name} must have shape {shapes[0]} "
                                                     f"(x_next, x_prev, sf, sa), got {tuple(shape)}")
                    nbytes = int(np.prod(shape)) * dtype.itemsize
                    if info.file_size != fh.tell() + nbytes:
                        raise ConfigError(key, path, f"{arr_name}'s header says {nbytes} bytes of data, the "
                                                     f"archive holds {info.file_size - fh.tell()}")
                    data = fh.read(nbytes)
                    fh.read()  # to the end of the member: zipfile checks its CRC there
                if len(data) != nbytes:
                    raise ConfigError(key, path, f"{arr_name} is truncated")
                arrays[arr_name] = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    except ConfigError:
        raise
    except Exception as err:  # noqa: BLE001 - any unreadable file (bad zip, bad CRC, bad header) is an input error
        text = str(err).splitlines()[0] if str(err) else ""
        raise ConfigError(key, path, f"could not be read as .npz ({type(err).__name__}: {text})") from None
    out = {}
    for arr_name, ref in zip(names, prior.cpts, strict=True):
        arr = np.asarray(arrays[arr_name], dtype=np.float64)
        if arr.shape == ref.shape[:-1]:
            arr = np.stack([arr, arr], axis=-1)
        if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
            raise ConfigError(key, path, f"{arr_name} entries must be probabilities in [0, 1]")
        sums = arr.sum(axis=0)
        if not np.allclose(sums, 1.0, atol=1e-5):
            bad = np.argwhere(~np.isclose(sums, 1.0, atol=1e-5))[0].tolist()
            raise ConfigError(key, path, f"every column of {arr_name} must sum to 1; column {bad} "
                                         f"sums to {sums[tuple(bad)]:.6g}")
        out[arr_name] = arr
    return out


def load_prior_file(path: str):
    """The ``file`` initial DDN (``agent.cpt_file``): an ``.npz`` with ``cpt_D``, ``cpt_HA``, ``cpt_BT``, ``cpt_TVF``.

    Each array is ``T_X[x_next, x_prev, sf, sa]`` (column-stochastic) or already has the HV axis.
    Raises ConfigError naming ``agent.cpt_file`` on a missing or non-zip file, a wrong header, shape
    or size (checked before any array is read: :func:`read_prior_arrays`) or a column that does not
    sum to 1.
    """
    arrays = read_prior_arrays(path)
    prior = ddn_lib.paper_prior()
    cpts = [jnp.asarray(arrays[f"cpt_{name}"], dtype=ref.dtype)
            for name, ref in zip(("D", "HA", "BT", "TVF"), prior.cpts, strict=True)]
    return prior._replace(cpts=tuple(cpts))
