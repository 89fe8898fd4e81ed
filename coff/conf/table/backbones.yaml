# @package _global_
# docs/results.md 4.2 (Predator and CoFF inside Predator against the GeoTransformer pair): the four step-400
# models, CoFF ones with all_valid, on every planar test pair, the planar pairs of every 4th test pair scored
# from the same results:
#   coff eval -m +table=backbones dataset.root=MINI checkpoints.geometry=G.pth checkpoints.coff=C.pth \
#       checkpoints.predator=P.pth checkpoints.coff_predator=CP.pth out=results/backbones
#   coff report results/backbones --out backbones.md
# (the training commands of the four models: docs/results.md 4.2)
defaults:
  - override /dataset: threedmatch

checkpoints:
  geometry: ???
  coff: ???
  predator: ???
  coff_predator: ???
rows:
  geometry: ["checkpoint=${checkpoints.geometry}"]
  coff: ["checkpoint=${checkpoints.coff}", model.select=all_valid]
  predator: ["checkpoint=${checkpoints.predator}"]
  coff_predator: ["checkpoint=${checkpoints.coff_predator}", model.select=all_valid]
dataset:
  subset: {planar_min: 0.7}
subsets:
  quarter: {stride: 4}   # stride before the planar cut: the planar entries of every 4th pair

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}
  sweeper:
    params:
      row: geometry,coff,predator,coff_predator
      dataset.benchmark: 3DMatch,3DLoMatch
