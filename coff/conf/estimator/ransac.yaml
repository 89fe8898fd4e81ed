# Open3D correspondence RANSAC. Official evaluation settings: 0.05 m, 3-point samples, 50,000
# iterations. The official helper scores every hypothesis (no checkers, no refits): for that, set
# edge_length_threshold: null, refine_iterations: 0, confidence: 1.0 (slow on FPFH matches: 40-110 s).
name: ransac
distance_threshold: 0.05
max_iterations: 50000
confidence: 0.999
ransac_n: 3
seed: 7351
edge_length_threshold: 0.9     # reject samples whose edge lengths disagree (Open3D checker)
refine_iterations: 20          # Procrustes refits on the inliers until they stop changing
min_inliers: 10                # fewer inliers marks the result failed
min_inlier_ratio: 0.03         # so does a smaller share of agreeing correspondences: FPFH + RANSAC's success rule, calibrated (docs/results.md 5)
deterministic: true            # one Open3D thread: the same transform every run
