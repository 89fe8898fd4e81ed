# @package _global_
# docs/results.md 4.1, Table D (which fusion stage): CoFF's stages on and off, each combination its own trained
# model (the "none" row is the geometry-only twin), all_valid, on the planar pairs of every 4th test pair:
#   coff eval -m +table=ablation_fusion dataset.root=MINI checkpoints.none=TWIN.pth checkpoints.pixel_only=P.pth \
#       checkpoints.patch_only=Q.pth checkpoints.both=COFF.pth out=results/table_d
#   coff report results/table_d --out table_d.md
# (the training commands of the four models: docs/results.md 4.1)
defaults:
  - override /dataset: threedmatch

checkpoints:
  none: ???
  pixel_only: ???
  patch_only: ???
  both: ???
rows:
  none: ["checkpoint=${checkpoints.none}"]
  pixel_only: ["checkpoint=${checkpoints.pixel_only}", model.select=all_valid]   # stage 1 only (fusion=none)
  patch_only: ["checkpoint=${checkpoints.patch_only}", model.select=all_valid]   # stage 2 only (no pixel features)
  both: ["checkpoint=${checkpoints.both}", model.select=all_valid]
dataset:
  subset: {stride: 4, planar_min: 0.7}

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}
  sweeper:
    params:
      row: none,pixel_only,patch_only,both
      dataset.benchmark: 3DMatch,3DLoMatch
