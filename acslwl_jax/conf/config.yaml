# The embedded default configuration of acslwl-run. Every key, its meaning, default and range:
# docs/configuration.md. The schema (types, unknown keys rejected) is acslwl_jax/config.py.
defaults:
  - config_schema
  - _self_

hydra:
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys:
          - experiment.seed
          - experiment.name
          - output.dir
          - output.resume
          - output.progress
          - output.figures
          - experiment.chunk_size
          - hydra.launcher.n_jobs
