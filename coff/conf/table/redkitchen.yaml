# @package _global_
# docs/results.md 4, "Real data, 7-scenes-redkitchen": the 164 official pairs (3DMatch / 3DLoMatch gt.log),
# never trained or tuned on:
#   coff eval -m +table=redkitchen roots.rk=RK roots.fpfh=RK25 checkpoints.coff=COFF.pth checkpoints.geometry=TWIN.pth \
#       out=results/redkitchen
#   coff report results/redkitchen --out redkitchen.md
# (RK: the layout of docs/results.md 4, 4 cm fragments with pixel features of the CoFF model's own encoder; RK25: the
# same layout over the shared 2.5 cm fragments, no images, for FPFH + RANSAC.)
defaults:
  - override /dataset: threedmatch

checkpoints:
  coff: ???
  geometry: ???
roots:
  rk: ???
  fpfh: ???
rows:
  # Open3D FPFH + RANSAC at its 2.5 cm default, normals facing the sensor (docs/results.md 5.1)
  fpfh_ransac: ["dataset.root=${roots.fpfh}", "backbone.orient_normals_towards=[0,0,0]"]
  geometry: ["checkpoint=${checkpoints.geometry}"]
  coff_all_valid: ["checkpoint=${checkpoints.coff}", model.select=all_valid]
  coff_oracle_gt: ["checkpoint=${checkpoints.coff}", model.select=oracle_gt]   # the official test path: uses the GT
  coff_predicted: ["checkpoint=${checkpoints.coff}", model.select=predicted]
dataset:
  root: ${roots.rk}
  source: gt_log
  split: test

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}   # one folder per row and benchmark, the same on a rerun (it resumes)
  sweeper:
    params:
      row: fpfh_ransac,geometry,coff_all_valid,coff_oracle_gt,coff_predicted
      dataset.benchmark: 3DMatch,3DLoMatch
