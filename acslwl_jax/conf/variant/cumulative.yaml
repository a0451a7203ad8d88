# @package _global_
# EM on every epoch's transitions so far (em.data=cumulative). Since the SPEC §6 revision this is
# the default, so the variant changes nothing; it is kept so that old commands still run.
#   acslwl-run +variant=cumulative      (same as acslwl-run)
#   acslwl-run +variant=epoch           (the old default: the last epoch only)
em:
  data: cumulative
