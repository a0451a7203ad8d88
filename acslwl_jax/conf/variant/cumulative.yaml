# @package _global_
# EM on every epoch's transitions so far, not only the last epoch's (em.data: epoch -> cumulative).
# Differs from SPEC §5/§6 defaults only in em.data. Defensible: the paper's step "repeat (a) and
# (b) ... until convergence of new CPTs" does not say whether earlier epochs' samples are dropped;
# keeping them is the usual reading of re-estimation and stops the CPTs from flipping between the
# behaviours of alternate epochs (docs/reproduction.md, claim 5).
#   acslwl-run +variant=cumulative
em:
  data: cumulative
