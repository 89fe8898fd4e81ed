# @package _global_
# docs/results.md 4, "Synthetic test split": every 4th pair of the synthetic test split's 3DMatch and
# 3DLoMatch benchmarks, each row run once and its planar / non-planar rows scored from the same results:
#   coff eval -m +table=synthetic dataset.root=MINI checkpoints.coff=COFF.pth checkpoints.geometry=TWIN.pth out=results/synthetic
#   coff report results/synthetic --out synthetic.md
# (MINI: the 4 cm fragments with pixel features, docs/results.md 2.) One row: row=coff_all_valid; another
# split of the pairs: dataset.subset.stride=1 (every pair).
defaults:
  - override /dataset: threedmatch

checkpoints:
  coff: ???
  geometry: ???
rows:
  fpfh_ransac: [backbone.voxel_size=0.04]             # Open3D FPFH + RANSAC at the fragments' voxel
  geometry: ["checkpoint=${checkpoints.geometry}"]
  coff_all_valid: ["checkpoint=${checkpoints.coff}", model.select=all_valid]
  coff_oracle_gt: ["checkpoint=${checkpoints.coff}", model.select=oracle_gt]   # the official test path: uses the GT
  coff_predicted: ["checkpoint=${checkpoints.coff}", model.select=predicted]
dataset:
  subset: {stride: 4}
subsets:
  planar: {planar_min: 0.7}
  nonplanar: {planar_max: 0.7}

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}   # one folder per row and benchmark, the same on a rerun (it resumes)
  sweeper:
    params:
      row: fpfh_ransac,geometry,coff_all_valid,coff_oracle_gt,coff_predicted
      dataset.benchmark: 3DMatch,3DLoMatch
