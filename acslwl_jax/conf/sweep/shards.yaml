# @package _global_
# One experiment split into seed-range shards: 4 jobs of 1,024 seeds = seeds 0 .. 4,095.
# Each job runs seeds [experiment.seed_start, experiment.seed_start + n_seeds); a seed's key is
# fold_in(PRNGKey(experiment.seed), global index), so every per-seed row equals the one-run row,
# and the aggregation merges the shards (jobs differing only in experiment.seed_start) into one
# group over all 4,096 seeds (docs/sweeps.md "Seed-range shards").
#   acslwl-run -m +sweep=shards                                       # 4 x 1,024 seeds
#   acslwl-run -m +sweep=shards experiment.n_seeds=65536 "experiment.seed_start=range(0,1048576,65536)"
#   acslwl-run -m +sweep=shards hydra/launcher=slurm hydra.launcher.partition=gpu   # one task each
experiment:
  name: shards
  n_seeds: 1024
hydra:
  sweeper:
    params:
      experiment.seed_start: range(0,4096,1024)
