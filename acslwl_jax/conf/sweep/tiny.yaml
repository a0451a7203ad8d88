# @package _global_
# Not a study: a size preset that makes any run or study take seconds (tests, smoke checks).
# Combine it with a study by listing it last:  acslwl-run -m "+sweep=[alpha,tiny]" ...
# (a later option of the group overrides an earlier one; tiny sets no name and no grid).
experiment:
  n_seeds: 4
  t_max: 15
  max_epochs: 2
em:
  max_iters: 3
  gradient_steps: 5
output:
  trace_seeds: 1
  progress: false
surprise:
  calibration_seeds: 32
