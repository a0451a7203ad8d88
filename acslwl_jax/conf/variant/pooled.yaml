# @package _global_
# Related variables by the pooled surprise test over an epoch's latent events (surprise.test:
# per_step -> pooled). Differs from SPEC §4 defaults only in surprise.test. Defensible: the paper's
# own test rests on a theorem about sqrt(n) D_S over n observations, and its future-work section
# asks for a test over several observations; a single-step test cannot reject in binary cells
# whose rare outcome has probability above 1 / (1 + 1.96^2) = 0.207 (docs/reproduction.md).
#   acslwl-run +variant=pooled
surprise:
  test: pooled
