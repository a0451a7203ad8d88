"""The embedded Hydra configuration of acslwl-run (a package, so Hydra finds it when installed)."""
