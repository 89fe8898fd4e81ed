# @package hydra.launcher
# `coff train -m hydra/launcher=slurm_ddp trainer.accelerator=gpu trainer.devices=4 trainer.strategy=ddp_find_unused_parameters_true ...`:
# every job of the sweep is one SLURM job (submitit), with one task per GPU; Lightning reads the SLURM
# environment and joins the tasks into one DDP run, so trainer.devices must equal tasks_per_node.
# Any field of Hydra's submitit_slurm launcher can be overridden: hydra.launcher.partition=gpu ...
defaults:
  - submitit_slurm

gpus_per_node: 4
tasks_per_node: ${.gpus_per_node}
nodes: 1
cpus_per_task: 8
mem_gb: 64
timeout_min: 1440
