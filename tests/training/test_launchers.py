"""The SLURM launcher preset (``hydra/launcher=slurm_ddp``, issue 13 point 5) composes on top of Hydra's
submitit launcher with one task per GPU, the layout Lightning's SLURM environment turns into DDP."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from coff.config import config_dir


def test_the_slurm_ddp_launcher_runs_one_task_per_gpu():
    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = compose("train", ["hydra/launcher=slurm_ddp", "hydra.launcher.gpus_per_node=2"], return_hydra_config=True)
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
    assert launcher["_target_"] == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher["gpus_per_node"] == launcher["tasks_per_node"] == 2 and launcher["nodes"] == 1
    assert launcher["timeout_min"] == 1440 and launcher["partition"] is None  # the cluster's default partition


def test_the_joblib_launcher_is_installed_for_local_parallel_sweeps():
    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = compose("eval", ["dataset=threedmatch", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"],
                      return_hydra_config=True)
    assert cfg.hydra.launcher.n_jobs == 2 and "JoblibLauncher" in cfg.hydra.launcher._target_
