# CoFF stage-2 fusion: Linear([f3D, f2D]) replaces the fused superpoint rows (SPEC 7.2).
name: linear_concat
geometric_dim: null   # null: the model's superpoint feature width (CoFF 256; CoFF-in-Predator its gnn_dim)
image_dim: 256
output_dim: null      # null: the same
renormalize: false    # official: fused rows stay unnormalised (SPEC 17.2)
