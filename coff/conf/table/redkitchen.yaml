# @package _global_
# docs/results.md 4, "Real data, 7-scenes-redkitchen": the 164 official pairs (3DMatch / 3DLoMatch gt.log),
# never trained or tuned on:
#   coff eval -m +table=redkitchen dataset.root=RK checkpoints.coff=COFF.pth checkpoints.geometry=TWIN.pth out=results/redkitchen
#   coff report results/redkitchen --out redkitchen.md
# (RK: the layout of docs/results.md 4, 4 cm fragments with pixel features of the CoFF model's own encoder.)
defaults:
  - override /dataset: threedmatch

checkpoints:
  coff: ???
  geometry: ???
rows:
  geometry: ["checkpoint=${checkpoints.geometry}"]
  coff_all_valid: ["checkpoint=${checkpoints.coff}", model.select=all_valid]
  coff_oracle_gt: ["checkpoint=${checkpoints.coff}", model.select=oracle_gt]   # the official test path: uses the GT
  coff_predicted: ["checkpoint=${checkpoints.coff}", model.select=predicted]
dataset:
  source: gt_log
  split: test

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}   # one folder per row and benchmark, the same on a rerun (it resumes)
  sweeper:
    params:
      row: geometry,coff_all_valid,coff_oracle_gt,coff_predicted
      dataset.benchmark: 3DMatch,3DLoMatch
