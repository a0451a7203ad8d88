# @package _global_
# Detection vs the surprise test: its level, the latent-event threshold, the test mode.
# How the detection of the fence depends on the level of the observation surprise test, the IP_HV
# threshold of a latent event and the test mode (SPEC §3, §4).
#   acslwl-run -m +sweep=alpha                      # 3 x 3 x 2 = 18 jobs of 1,024 seeds
#   acslwl-run -m +sweep=alpha experiment.n_seeds=4096 hydra/launcher=joblib hydra.launcher.n_jobs=2
# Output: multirun/alpha/<timestamp>/<override_dirname>/ ; aggregate.parquet at the end.
# surprise.detect_threshold=null means the SPEC default 1 - alpha/2.
experiment:
  name: alpha
  n_seeds: 1024
hydra:
  sweeper:
    params:
      surprise.alpha: 0.01,0.05,0.1
      surprise.detect_threshold: null,0.9,0.99
      surprise.test: per_step,pooled
