# @package _global_
# The learned HV model vs the EM variant: prior weight, HV = 0 slice, initialisation, method.
# The CPT estimation with the hidden variable (SPEC §5): the prior's MAP weight, the HV = 0 slice,
# the initial assignment and the method (hard EM, Algorithm 1, vs the optax marginal-likelihood
# fit).
#   acslwl-run -m +sweep=em                         # 3 x 2 x 2 x 2 = 24 jobs of 1,024 seeds
experiment:
  name: em
  n_seeds: 1024
hydra:
  sweeper:
    params:
      em.kappa: 0.1,1.0,10.0
      em.update_hv0: false,true
      em.init: threshold,sample
      em.method: hard,gradient
