# The embedded default configuration of acslwl-run. Every key, its meaning, default and range:
# docs/configuration.md. The schema (types, unknown keys rejected) is acslwl_jax/config.py.
defaults:
  - config_schema
  - _self_

hydra:
  # With output.dir set, the run directory IS output.dir (no ./outputs litter), and a sweep's jobs go
  # to output.dir/<override_dirname> (one directory per job). acslwl_or: the first non-null argument.
  run:
    dir: ${acslwl_or:${output.dir},outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}}
  sweep:
    dir: ${acslwl_or:${output.dir},multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}}
    # A job's directory is its overrides as ONE path component: a '/' in a value is written %2F
    # (and '%' as %25), so no override value can put a job directory outside the sweep's.
    subdir: ${acslwl_dirname:${hydra.job.override_dirname}}
  # The job writes .hydra/ itself, into its staging directory, so a finished job's .hydra/ is part
  # of its atomic commit and a skipped job's is never rewritten (store.RunDirectory).
  output_subdir: null
  # Log: the summary goes to stdout as plain text and, with timestamps, to <run dir>/acslwl-run.log,
  # opened only when something is logged (a skipped or refused job leaves no log behind). JAX's
  # INFO lines about absent backends ("Unable to initialize backend 'tpu'") are not shown.
  job_logging:
    formatters:
      plain:
        format: "%(message)s"
    handlers:
      console:
        formatter: plain
      file:
        # Opened with O_NOFOLLOW: a planted link in place of the log is never written through.
        class: acslwl_jax.cli.RunLogHandler
        delay: true
    loggers:
      jax:
        level: WARNING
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
    name: acslwl-run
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
          - output.wait
          - output.figures
          - experiment.chunk_size
          - experiment.workers
          - hydra.launcher.n_jobs
          - sweep
          - logger
