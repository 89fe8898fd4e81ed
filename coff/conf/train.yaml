# `coff train`: every registry is a config group; experiment presets live in experiment/.
# The loss and the optimiser follow the model: loss/<model>.yaml and optim/<model>.yaml hold each model
# family's official training settings (override with loss=... / optim=... / optim.lr=...).
defaults:
  - backbone: kpconv_fpn
  - matcher: geotransformer
  - estimator: lgr
  - fusion: linear_concat
  - image_encoder@patch_encoder: lcd_patchnet      # the image side of CoFF models (unused by geometry-only ones)
  - image_encoder@pixel_encoder: pri3d_res50unet
  - view_selector: complement
  - patch_builder: bbox_largest
  - model: coff
  - dataset@data.train: threedmatch
  - dataset@data.val: threedmatch
  - loss: ${model}
  - optim: ${model}
  - scale: full                                        # full | mini (experiment/mini_common)
  - _self_
  - optional model_scale@_global_: ${scale}_${model}   # resizes the model, e.g. model_scale/mini_predator.yaml
  - experiment: null

seed: 7351
ckpt_path: null          # a Lightning checkpoint to resume from (exactly)

data:
  num_workers: 0
  batch_size: 1            # pairs per optimiser step (gradient accumulation: the mean of the pairs' gradients)
  curriculum: null         # not official: data.curriculum="{overlap_min: 0.5, pairs: 1500}": the first 1500 pairs overlap >= 0.5
  train: {split: train, augment: true, point_limit: 30000}
  val: {split: val, augment: false}

training:
  num_fine_targets: 128        # GT superpoint pairs fine matching is trained on (SPEC 8.5)
  fine_overlap_threshold: 0.1
  num_patch_pairs: 100         # GT pairs of the patch loss (SPEC 6.3)
  fusion_selection: all_valid  # all_valid (as at inference) | gt_pairs (official: fuse the patch pairs)
  matching_radius: 0.05        # of the GT superpoint pairs (SPEC 8.2)
  overlap_radius: 0.0375       # of the GT point correspondences (Predator, SPEC_PREDATOR 2.1)

checkpoint:
  every_n_train_steps: null    # also checkpoint every N steps (checkpoints are written every epoch)

trainer:
  max_epochs: 20
  max_steps: -1
  accelerator: auto
  devices: 1
  strategy: auto
  limit_train_batches: null
  limit_val_batches: null
  log_every_n_steps: 10
  deterministic: warn
  num_sanity_val_steps: 0
  enable_progress_bar: true

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [data.train.root, data.val.root, ckpt_path, trainer.accelerator]   # paths make poor folder names
