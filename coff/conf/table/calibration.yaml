# @package _global_
# docs/results.md 5, "Can a success be trusted?": each model family's success flag before its calibrated
# rule, on the synthetic val pairs (where the rule is fitted), the synthetic test pairs and the real
# redkitchen pairs (only measured):
#   coff eval -m +table=calibration roots.synthetic=MINI_S roots.rk=RK roots.fpfh=RK25 \
#       checkpoints.coff=COFF.pth checkpoints.geometry=TWIN.pth out=results/calibration
#   python -m coff.tools.success_calibration results/calibration --fit-on val
# Every row runs under the rule its family had before (issue F): RANSAC >= 10 inliers, LGR >= 3, no share
# of the correspondences; the tool fits each family's rule on the val rows and applies it on top of the
# stored flags to every row of that family (it counts the estimator's own inliers). FPFH + RANSAC runs at
# its defaults (2.5 cm features, Open3D's normal signs: docs/results.md 5.1), as when the rule was fitted.
# (roots.synthetic: the 4 cm synthetic fragments with the CoFF model's pixel features, val and test
# scenes; roots.rk / roots.fpfh: docs/results.md 4's redkitchen layouts, 4 cm with pixel features / 2.5 cm.)
defaults:
  - override /dataset: threedmatch

checkpoints:
  coff: ???
  geometry: ???
roots:
  synthetic: ???
  rk: ???
  fpfh: ???
rows:
  fpfh_val: ["dataset.root=${roots.synthetic}", dataset.benchmark=val, estimator.min_inlier_ratio=0]
  fpfh_3DMatch: ["dataset.root=${roots.synthetic}", dataset.benchmark=3DMatch, estimator.min_inlier_ratio=0]
  fpfh_3DLoMatch: ["dataset.root=${roots.synthetic}", dataset.benchmark=3DLoMatch, estimator.min_inlier_ratio=0]
  fpfh_redkitchen_3DMatch: ["dataset.root=${roots.fpfh}", dataset.source=gt_log, dataset.split=test,
                            dataset.benchmark=3DMatch, estimator.min_inlier_ratio=0]
  fpfh_redkitchen_3DLoMatch: ["dataset.root=${roots.fpfh}", dataset.source=gt_log, dataset.split=test,
                              dataset.benchmark=3DLoMatch, estimator.min_inlier_ratio=0]
  coff_val: ["checkpoint=${checkpoints.coff}", model.select=all_valid, "dataset.root=${roots.synthetic}",
             dataset.benchmark=val, estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  coff_3DMatch: ["checkpoint=${checkpoints.coff}", model.select=all_valid, "dataset.root=${roots.synthetic}",
                 dataset.benchmark=3DMatch, estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  coff_3DLoMatch: ["checkpoint=${checkpoints.coff}", model.select=all_valid, "dataset.root=${roots.synthetic}",
                   dataset.benchmark=3DLoMatch, estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  coff_redkitchen_3DMatch: ["checkpoint=${checkpoints.coff}", model.select=all_valid, "dataset.root=${roots.rk}",
                            dataset.source=gt_log, dataset.split=test, dataset.benchmark=3DMatch,
                            estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  coff_redkitchen_3DLoMatch: ["checkpoint=${checkpoints.coff}", model.select=all_valid, "dataset.root=${roots.rk}",
                              dataset.source=gt_log, dataset.split=test, dataset.benchmark=3DLoMatch,
                              estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  geometry_val: ["checkpoint=${checkpoints.geometry}", "dataset.root=${roots.synthetic}", dataset.benchmark=val,
                 estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  geometry_3DMatch: ["checkpoint=${checkpoints.geometry}", "dataset.root=${roots.synthetic}", dataset.benchmark=3DMatch,
                     estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  geometry_3DLoMatch: ["checkpoint=${checkpoints.geometry}", "dataset.root=${roots.synthetic}",
                       dataset.benchmark=3DLoMatch, estimator.min_inliers=3, estimator.min_inlier_ratio=0]
  geometry_redkitchen_3DMatch: ["checkpoint=${checkpoints.geometry}", "dataset.root=${roots.rk}", dataset.source=gt_log,
                                dataset.split=test, dataset.benchmark=3DMatch, estimator.min_inliers=3,
                                estimator.min_inlier_ratio=0]
  geometry_redkitchen_3DLoMatch: ["checkpoint=${checkpoints.geometry}", "dataset.root=${roots.rk}", dataset.source=gt_log,
                                  dataset.split=test, dataset.benchmark=3DLoMatch, estimator.min_inliers=3,
                                  estimator.min_inlier_ratio=0]

hydra:
  sweep:
    subdir: ${row}   # one folder per row, the same on a rerun (it resumes)
  sweeper:
    params:
      row: fpfh_val,fpfh_3DMatch,fpfh_3DLoMatch,fpfh_redkitchen_3DMatch,fpfh_redkitchen_3DLoMatch,coff_val,coff_3DMatch,coff_3DLoMatch,coff_redkitchen_3DMatch,coff_redkitchen_3DLoMatch,geometry_val,geometry_3DMatch,geometry_3DLoMatch,geometry_redkitchen_3DMatch,geometry_redkitchen_3DLoMatch
