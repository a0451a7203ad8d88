# The first search (issue #15, docs/operating-region.md) on acslwl-search: a seeded TPE study of one scalar.
# Its value is the number of the paper's claims that hold plus a tie-break in [0, 1) from the claims'
# margins (the objective `objective`, acslwl_jax/output/objective.py). It ran first as
# `acslwl-run -m +sweep=detour_search` (hydra-optuna-sweeper, optuna 2.10, a sqlite study), which this
# file replaces with the same space, sampler settings, seeds and enqueued points (the trial sequence
# is not the old one: Optuna's TPE has changed since, and the sampler seed is now drawn per
# invocation and worker from sampler.seed, acslwl_jax/study.py).
#   acslwl-search search=detour_tpe                          # 24 trials of 512 seeds
#   acslwl-search search=detour_tpe search.enqueue=[grouped_heading,grouped_heading_cheap]   # add points
name: detour_search_tpe
dir: null  # null: multirun/detour_search_tpe
storage: null
n_trials: 24
seeds: 512
workers: 1
max_failed: 3
sampler:
  name: tpe
  seed: 15
  n_startup_trials: 6
objectives:
  objective: maximize
overrides:
  - experiment.name=detour_search
  - surprise.calibration_seeds=2048
space:
  # The appendix prior (SPEC §2; the paper: 0.2, 0.5, 0.6, 0.65, 0.99, 0.95, 0), each range around the
  # paper's value.
  agent.p: {type: float, low: 0.1, high: 0.9}
  agent.l_left: {type: float, low: 0.3, high: 0.9}
  agent.l_straight: {type: float, low: 0.3, high: 0.9}
  agent.l_right: {type: float, low: 0.3, high: 0.9}
  agent.c_straight: {type: float, low: 0.95, high: 0.999}
  agent.c_aside: {type: float, low: 0.9, high: 0.999}
  agent.d_up: {type: float, low: 0.0, high: 0.1}
  # The utility (SPEC §2; the paper: -2, -1, 10, -10, 0.1).
  utility.depth: {type: float, low: -3.0, high: -1.0}
  utility.heading: {type: float, low: -2.0, high: -0.5}
  utility.tvf: {type: float, low: 5.0, high: 15.0}
  utility.bump: {type: float, low: -15.0, high: -5.0}
  utility.energy_scale: {type: float, low: 0.0, high: 0.2}
  # Detection and learning switches (SPEC §3-§6).
  surprise.test: {type: categorical, choices: [per_step, pooled]}
  surprise.alpha: {type: categorical, choices: [0.01, 0.05, 0.1]}
  surprise.detect_threshold: {type: categorical, choices: [0.975, 0.99, 0.999]}  # overridden by calibration=model_world
  surprise.calibration: {type: categorical, choices: [none, model_world]}
  em.data: {type: categorical, choices: [cumulative, posterior, epoch]}
  em.kappa: {type: float, low: 0.1, high: 10.0, log: true}
# The points of the first search (scripts/seed_search.py before acslwl-search); the grouped_* ones were
# added while it ran, after the pilot showed that the no-fence detections are HA changes of prior
# probability 0 (docs/operating-region.md).
points:
  # The SPEC defaults (the paper's prior and utility, per-step test at alpha = 0.05).
  paper: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0,
    utility.heading: -1.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # agent.p = 0.65 (SPEC §8: from p = 0.65 the agent climbs back).
  sidestep: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0,
    utility.heading: -1.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # p = 0.65, a side step does not raise the predicted touch probability, side steps nearly free.
  cheap_aside: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.99, agent.d_up: 0.0, utility.depth: -2.0,
    utility.heading: -1.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.02,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # The SPEC defaults with calibrated detection.
  calibrated: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0,
    utility.heading: -1.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: model_world, em.data: cumulative, em.kappa: 1.0}
  # p = 0.65, a heading bin costs a depth bin and a depth increase is possible (d_up > 0).
  grouped_heading: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.1, utility.depth: -2.0,
    utility.heading: -2.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # grouped_heading with cheap side steps.
  grouped_heading_cheap: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.99, agent.d_up: 0.1, utility.depth: -2.0,
    utility.heading: -2.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.02,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # grouped_heading with |C_U| >= 3.09 for a latent event.
  grouped_strict: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.1, utility.depth: -2.0,
    utility.heading: -2.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.999,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
  # grouped_heading with calibrated detection.
  grouped_calibrated: {agent.p: 0.65, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.1, utility.depth: -2.0,
    utility.heading: -2.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.975,
    surprise.calibration: model_world, em.data: cumulative, em.kappa: 1.0}
  # grouped_strict at the paper's p = 0.2.
  grouped_paper_strict: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65,
    agent.c_straight: 0.99, agent.c_aside: 0.95, agent.d_up: 0.1, utility.depth: -2.0,
    utility.heading: -2.0, utility.tvf: 10.0, utility.bump: -10.0, utility.energy_scale: 0.1,
    surprise.test: per_step, surprise.alpha: 0.05, surprise.detect_threshold: 0.999,
    surprise.calibration: none, em.data: cumulative, em.kappa: 1.0}
enqueue: [paper, sidestep, cheap_aside, calibrated]  # evaluated first, in this order
