# Open3D RANSAC with Predator's evaluation settings (SPEC_PREDATOR 5): scored against all sampled ref
# points (feature-matching RANSAC), 0.05 m, 3-point samples, edge-length 0.9 + distance checkers,
# 50,000 iterations with no early stop (what RANSACConvergenceCriteria(50000, 1000) means in Open3D
# >= 0.12), no refits, Open3D seed 0. One Open3D thread: reproducible, and the official transform of
# the parity fixture exactly.
name: ransac
distance_threshold: 0.05
max_iterations: 50000
confidence: 1.0
ransac_n: 3
seed: 0
edge_length_threshold: 0.9
refine_iterations: 0
min_inliers: 10
min_inlier_ratio: 0.05   # fewer agreeing correspondences marks the registration failed (see README: success)
deterministic: true
