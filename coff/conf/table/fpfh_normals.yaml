# @package _global_
# docs/results.md 5.1, FPFH's normal signs on the real redkitchen pairs (the 164 official ones, 2.5 cm
# fragments): Open3D's own signs (the default) against normals facing the sensor:
#   coff eval -m +table=fpfh_normals roots.fpfh=RK25 out=results/fpfh_normals
#   coff report results/fpfh_normals --out fpfh_normals.md
# (RK25: docs/results.md 4's layout over the shared 2.5 cm fragments. The third choice, towards each
# cloud's centroid, backbone.orient_normals_towards=centroid, was not measured on these pairs.)
defaults:
  - override /dataset: threedmatch

roots:
  fpfh: ???
rows:
  fpfh_open3d: [backbone.orient_normals_towards=null]
  fpfh_sensor: ["backbone.orient_normals_towards=[0,0,0]"]   # the fragments are stored in their first camera's frame
dataset:
  root: ${roots.fpfh}
  source: gt_log
  split: test

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}   # one folder per row and benchmark, the same on a rerun (it resumes)
  sweeper:
    params:
      row: fpfh_open3d,fpfh_sensor
      dataset.benchmark: 3DMatch,3DLoMatch
