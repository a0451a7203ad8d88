# Where does learning to detour emerge? A seeded NSGA-II search over the final-model claims (issue #25 item 5).
# acslwl-search (acslwl_jax/search.py, docs/sweeps.md): each trial is a full run (`seeds` seeds, the
# SPEC defaults for the learning loop, plus the no-fence control of claim 0) in
# <dir>/trials/<number>/; its values are three objectives of its claims (acslwl_jax/output/objective.py):
# the claims that hold (maximise), the learning-to-detour margin of claims 6 and 7 (maximise) and the
# no-fence false-detection rate of claim 0 (minimise). The result is the Pareto front (pareto.csv,
# study.best_trials). The space is the first search's (conf/search/detour_tpe.yaml: the prior family,
# the utility weights and the detection/learning switches) plus the two levers of SPEC §5 that the
# first search could not reach: sharing what is learned across actions (em.tying, em.tie_l2) and
# planning past one step (agent.horizon, agent.gamma), and the prior smoothing agent.zero_mass.
# (em.refit_every, SPEC §5, is not in the engine yet, so not in the space.) Adding a key is one line
# under `space:`.
#   acslwl-search                                             # this study, 64 trials of 512 seeds
#   acslwl-search search.workers=2                            # two trials at a time (processes)
#   acslwl-search search.n_trials=80                          # resume: continue to 80 finished trials
#   acslwl-search search.seeds=8 search.n_trials=2 experiment.t_max=10 experiment.max_epochs=2 search.dir=/tmp/s
# Resumable: the same command again continues the study in <dir>/journal.log (Optuna JournalStorage)
# until n_trials distinct configurations finished.
name: detour_search
dir: null  # null: multirun/detour_search
storage: null  # null: <dir>/journal.log
n_trials: 64  # finished trials (distinct configurations) when the study is done
seeds: 512  # experiment.n_seeds of every trial
workers: 1
max_failed: 3
sampler:
  name: nsga2
  seed: 25
  population_size: 16
objectives:
  claims_held: maximize
  detour_margin: maximize
  false_detection: minimize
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
  # Beyond the paper (SPEC §5): tying of the HV effect across actions, the planning horizon, prior smoothing.
  em.tying: {type: categorical, choices: [none, shared, hierarchical]}
  em.tie_l2: {type: float, low: 0.01, high: 10.0, log: true}  # used by shared / hierarchical only
  agent.horizon: {type: categorical, choices: [1, 3, 5]}
  agent.gamma: {type: float, low: 0.5, high: 0.99}  # used by horizon > 1 only
  agent.zero_mass: {type: float, low: 0.0, high: 0.05}
  # Refits within an epoch (SPEC §5): added after trial 67; the earlier trials ran with 0 (the default).
  em.refit_every: {type: categorical, choices: [0, 25]}
points:
  # The SPEC defaults (the paper's prior and utility, per-step test at alpha = 0.05).
  paper: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65, agent.c_straight: 0.99,
          agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0, utility.heading: -1.0, utility.tvf: 10.0,
          utility.bump: -10.0, utility.energy_scale: 0.1, surprise.test: per_step, surprise.alpha: 0.05,
          surprise.detect_threshold: 0.975, surprise.calibration: none, em.data: cumulative, em.kappa: 1.0,
          em.tying: none, em.tie_l2: 1.0, agent.horizon: 1, agent.gamma: 0.9, agent.zero_mass: 0.0}
  # +variant=detour_tpe (conf/variant/detour_tpe.yaml; +variant=detour until issue #25): the first search's best.
  detour: {agent.p: 0.449, agent.l_left: 0.307, agent.l_straight: 0.43, agent.l_right: 0.833, agent.c_straight: 0.999,
           agent.c_aside: 0.972, agent.d_up: 0.0208, utility.depth: -2.68, utility.heading: -1.32, utility.tvf: 6.7,
           utility.bump: -7.45, utility.energy_scale: 0.169, surprise.test: per_step, surprise.alpha: 0.01,
           surprise.detect_threshold: 0.99, surprise.calibration: none, em.data: posterior, em.kappa: 4.83,
           em.tying: none, em.tie_l2: 1.0, agent.horizon: 1, agent.gamma: 0.9, agent.zero_mass: 0.0}
  # The paper's learner with both levers (SPEC §5 defaults of the new keys: tie_l2 1, gamma 0.9).
  paper_shared_h5: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65, agent.c_straight: 0.99,
                    agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0, utility.heading: -1.0, utility.tvf: 10.0,
                    utility.bump: -10.0, utility.energy_scale: 0.1, surprise.test: per_step, surprise.alpha: 0.05,
                    surprise.detect_threshold: 0.975, surprise.calibration: none, em.data: cumulative, em.kappa: 1.0,
                    em.tying: shared, em.tie_l2: 1.0, agent.horizon: 5, agent.gamma: 0.9, agent.zero_mass: 0.0}
  paper_hier_h5: {agent.p: 0.2, agent.l_left: 0.5, agent.l_straight: 0.6, agent.l_right: 0.65, agent.c_straight: 0.99,
                  agent.c_aside: 0.95, agent.d_up: 0.0, utility.depth: -2.0, utility.heading: -1.0, utility.tvf: 10.0,
                  utility.bump: -10.0, utility.energy_scale: 0.1, surprise.test: per_step, surprise.alpha: 0.05,
                  surprise.detect_threshold: 0.975, surprise.calibration: none, em.data: cumulative, em.kappa: 1.0,
                  em.tying: hierarchical, em.tie_l2: 1.0, agent.horizon: 5, agent.gamma: 0.9, agent.zero_mass: 0.0}
  # The first search's best with both levers.
  detour_shared_h5: {agent.p: 0.449, agent.l_left: 0.307, agent.l_straight: 0.43, agent.l_right: 0.833,
                     agent.c_straight: 0.999, agent.c_aside: 0.972, agent.d_up: 0.0208, utility.depth: -2.68,
                     utility.heading: -1.32, utility.tvf: 6.7, utility.bump: -7.45, utility.energy_scale: 0.169,
                     surprise.test: per_step, surprise.alpha: 0.01, surprise.detect_threshold: 0.99,
                     surprise.calibration: none, em.data: posterior, em.kappa: 4.83,
                     em.tying: shared, em.tie_l2: 1.0, agent.horizon: 5, agent.gamma: 0.9, agent.zero_mass: 0.0}
enqueue: [paper, detour, paper_shared_h5, paper_hier_h5, detour_shared_h5]  # evaluated first
