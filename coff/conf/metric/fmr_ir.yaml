# Inlier ratio / feature-match recall / PIR (SPEC 12.1), scene-averaged over all pairs.
name: fmr_ir
num_correspondences: 5000     # top correspondences by score used for IR/FMR (null: all)
acceptance_radius: 0.1        # metres: a correspondence is an inlier below this residual (pkl GT)
inlier_ratio_threshold: 0.05  # FMR counts pairs with IR >= this (OFF: >=)
