# @package _global_
# The default experiment at 256 .. 16,384 seeds: interval widths and throughput.
# How the Wilson intervals of the rates shrink and how throughput (run.json seed_steps_per_s,
# aggregate wall_time_s) scales with the number of seeds.
#   acslwl-run -m +sweep=seeds_scaling              # 4 jobs; the largest holds 16,384 seeds
# On a small CPU the 16,384-seed job takes a while; experiment.chunk_size bounds its memory
# (it is excluded from the job directory name, so it can be changed on a resumed sweep).
experiment:
  name: seeds_scaling
hydra:
  sweeper:
    params:
      experiment.n_seeds: 256,1024,4096,16384
