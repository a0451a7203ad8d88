# @package _global_
# Where does learning to detour emerge? A seeded Optuna (TPE) search of the agent's design space.
# Issue #15, docs/operating-region.md. Every trial is a full run (512 seeds, the SPEC defaults for
# the learning loop) plus its no-fence control (claim 0); its value is the number of the paper's
# claims that hold (output/claims.py, claim 0 included) plus a tie-break in [0, 1) from the claims'
# margins (output/objective.py). The search space is the prior family (agent.*: the appendix's
# constants), the utility weights (utility.*) and the defensible algorithm switches (test mode,
# alpha, detection threshold, calibration, EM data and kappa).
#   acslwl-run -m +sweep=detour_search                    # 24 trials of 512 seeds, one after another
#   acslwl-run -m "+sweep=[detour_search,tiny]"           # 3 tiny trials in seconds (tests)
#   acslwl-run -m +sweep=detour_search search.n_trials=8  # resume: 8 more trials, same study
# Before the first trial, scripts/seed_search.py may enqueue the paper's point (and the points it
# lists) into the same storage, so that the first trials are the SPEC defaults and known variants.
# The study lives in <sweep dir>/study.db (sqlite; optuna.load_study(study_name="detour_search",
# storage="sqlite:///<sweep dir>/study.db")). The sweep directory has no timestamp, so running the
# command again continues the same study (its trials inform the sampler) with n_trials more trials.
# Trial directories are named by a digest of their overrides: a trial whose parameters were already
# run (DONE) is not re-run, its stored value is returned. A resumed session's sampler starts from
# the same seed, so its first random trials repeat finished points (then cheaply, from their files).
defaults:
  - override /hydra/sweeper: optuna

search:
  n_trials: 24
experiment:
  name: detour_search
  n_seeds: 512  # experiment.control's default adds the no-fence control run (claim 0) to every trial
surprise:
  calibration_seeds: 2048
hydra:
  sweep:
    dir: multirun/${experiment.name}
    subdir: ${acslwl_digest:${hydra.job.override_dirname}}
  sweeper:
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 15
      n_startup_trials: 6
    direction: maximize
    study_name: detour_search
    storage: sqlite:///${hydra.sweep.dir}/study.db
    n_trials: ${search.n_trials}
    n_jobs: 1
    params:
      # The appendix prior (SPEC §2; the paper: 0.2, 0.5, 0.6, 0.65, 0.99, 0.95, 0), each range
      # around the paper's value.
      agent.p: interval(0.1, 0.9)
      agent.l_left: interval(0.3, 0.9)
      agent.l_straight: interval(0.3, 0.9)
      agent.l_right: interval(0.3, 0.9)
      agent.c_straight: interval(0.95, 0.999)
      agent.c_aside: interval(0.9, 0.999)
      agent.d_up: interval(0.0, 0.1)
      # The utility (SPEC §2; the paper: -2, -1, 10, -10, 0.1).
      utility.depth: interval(-3.0, -1.0)
      utility.heading: interval(-2.0, -0.5)
      utility.tvf: interval(5.0, 15.0)
      utility.bump: interval(-15.0, -5.0)
      utility.energy_scale: interval(0.0, 0.2)
      # Detection and learning switches (SPEC §3-§6).
      surprise.test: choice(per_step, pooled)
      surprise.alpha: choice(0.01, 0.05, 0.1)
      surprise.detect_threshold: choice(0.975, 0.99, 0.999)  # overridden by calibration=model_world
      surprise.calibration: choice(none, model_world)
      em.data: choice(cumulative, posterior, epoch)
      em.kappa: tag(log, interval(0.1, 10.0))
