# Open3D correspondence RANSAC (official evaluation settings: 0.05 m, 3 points, 50,000 iterations).
name: ransac
distance_threshold: 0.05
max_iterations: 50000
ransac_n: 3
seed: 7351
