# @package _global_
# Track every run in MLflow (needs mlflow: python3 -m pip install -e ".[track]"); browse with `mlflow ui`.
# A single run is logged when it ends, into the MLflow experiment named experiment.name; a sweep's
# finished jobs are logged when the sweep ends, as one MLflow experiment <experiment.name>/<sweep dir
# name>. Params: the resolved config; metrics: rates, claims, margins, the learning curve per epoch;
# artifacts: summary.json, run.json, figures/. See docs/tracking.md.
hydra:
  callbacks:
    mlflow:
      _target_: acslwl_jax.callbacks.MLflowCallback
      # null: $MLFLOW_TRACKING_URI, else MLflow's default local store in the working directory
      # (./mlflow.db + ./mlruns/ with MLflow >= 3; the ./mlruns/ file store with MLflow 2)
      tracking_uri: null
      # null: experiment.name for a run, <experiment.name>/<sweep dir name> for a sweep
      experiment: null
      # exit with status 2 when logging fails (the run directories are written either way)
      strict: true
