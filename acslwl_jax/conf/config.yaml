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
  # After a sweep (-m): aggregate.parquet (+ figures) in hydra.sweep.dir; before it: thread caps
  # for the joblib launcher. Failure of the aggregation: error on stderr and exit status 2.
  # Switch off with hydra.callbacks.sweep.aggregate=false. See docs/sweeps.md.
  callbacks:
    sweep:
      _target_: acslwl_jax.callbacks.SweepCallback
      aggregate: true
      figures: true
      strict: true
      limit_threads: true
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
          - sweep
