# @package _global_
# EM re-estimates the HV = 0 slice of the children's CPTs too (em.update_hv0: false -> true).
# Differs from SPEC §5 only in em.update_hv0. Defensible: Algorithm 1 says "learn parameters
# Theta of DDN by MLE or MAP" without exempting the HV = 0 slice; SPEC keeps it fixed only because
# the paper's BT table prints the HV = 0 rows equal to the prior.
#   acslwl-run +variant=update_hv0
em:
  update_hv0: true
