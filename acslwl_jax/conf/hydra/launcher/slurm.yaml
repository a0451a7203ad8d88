# @package hydra.launcher
# A SLURM cluster preset (not loaded by default).
#
#   python3 -m pip install -e ".[slurm]"              # hydra-submitit-launcher (also in [dev])
#   acslwl-run -m +sweep=alpha hydra/launcher=slurm hydra.launcher.partition=gpu
#
# It extends the plugin's own `submitit_slurm` schema: without the plugin installed, selecting it
# fails at composition with "Could not load 'hydra/launcher/submitit_slurm'" (nothing is
# submitted). Run for real by tests/test_slurm.py on a single-node Slurm 22.05 cluster
# (scripts/slurm_cluster.sh) with hydra.launcher.partition=debug hydra.launcher.gpus_per_node=0
# hydra.launcher.cpus_per_task=1 hydra.launcher.mem_gb=2. Each job is an sbatch array task that
# runs python in the submitting environment (sbatch exports it: PATH, PYTHONPATH, the venv), so
# the package must be importable on the compute nodes from the same path.
# One job = one SLURM task with one GPU; all seeds of a job run in lock-step on that GPU. Adjust
# the resources below to your cluster (or override them on the command line). See docs/sweeps.md.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 120          # per job; a 1,024-seed default job takes minutes on one GPU
nodes: 1
tasks_per_node: 1
cpus_per_task: 4
gpus_per_node: 1
mem_gb: 32
array_parallelism: 32     # at most this many jobs of the sweep run at once
partition: null           # your cluster's GPU partition
setup:                    # shell lines run before each job (modules, venv)
  - export XLA_PYTHON_CLIENT_PREALLOCATE=false
