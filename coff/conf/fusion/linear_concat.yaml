# CoFF stage-2 fusion: Linear([f3D, f2D]) replaces the fused superpoint rows (SPEC 7.2).
name: linear_concat
geometric_dim: 256
image_dim: 256
output_dim: 256
renormalize: false     # official: fused rows stay unnormalised (SPEC 17.2)
