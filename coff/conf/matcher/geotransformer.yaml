# GeoTransformer coarse-to-fine matcher (SPEC 8), 3DMatch configuration.
name: geotransformer
input_dim: 1024          # = backbone init_dim * 2**num_stages
hidden_dim: 256
output_dim: 256
num_heads: 4
blocks: [self, cross, self, cross, self, cross]
sigma_d: 0.2
sigma_a: 15.0
angle_k: 3
reduction_a: max
num_points_in_patch: 64
num_correspondences: 256
dual_normalization: true
num_sinkhorn_iterations: 100
topk: 3
confidence_threshold: 0.05
mutual: true
use_dustbin: false
use_global_score: false
center_features: false   # not official: subtract each cloud's mean superpoint feature (docs/results.md 3.2)
