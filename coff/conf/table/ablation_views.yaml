# @package _global_
# docs/results.md 4.1, Table F (how stage 1 picks a view per point): each selector's model evaluated on the
# fragments whose pixel features that selector extracted (its own dataset root), all_valid, on the planar
# pairs of every 4th test pair:
#   coff eval -m +table=ablation_views checkpoints.complement=C.pth roots.complement=MINI checkpoints.mean=M.pth \
#       roots.mean=MINI_MEAN checkpoints.random=R.pth roots.random=MINI_RANDOM checkpoints.random_noquirk=N.pth \
#       roots.random_noquirk=MINI_RANDOM_NQ out=results/table_f
#   coff report results/table_f --out table_f.md
# (the extraction and training commands: docs/results.md 4.1)
defaults:
  - override /dataset: threedmatch

checkpoints:
  complement: ???
  mean: ???
  random: ???
  random_noquirk: ???
roots:
  complement: ???
  mean: ???
  random: ???
  random_noquirk: ???
rows:
  complement: ["checkpoint=${checkpoints.complement}", "dataset.root=${roots.complement}", model.select=all_valid]
  mean: ["checkpoint=${checkpoints.mean}", "dataset.root=${roots.mean}", model.select=all_valid]
  random: ["checkpoint=${checkpoints.random}", "dataset.root=${roots.random}", model.select=all_valid]
  random_noquirk: ["checkpoint=${checkpoints.random_noquirk}", "dataset.root=${roots.random_noquirk}", model.select=all_valid]
dataset:
  subset: {stride: 4, planar_min: 0.7}

hydra:
  sweep:
    subdir: ${row}_${dataset.benchmark}
  sweeper:
    params:
      row: complement,mean,random,random_noquirk
      dataset.benchmark: 3DMatch,3DLoMatch
