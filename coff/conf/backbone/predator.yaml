# Predator's KPFCNN for 3DMatch (SPEC_PREDATOR 3): the KPConv encoder of KPConv-FPN with InstanceNorm
# and no biases, the overlap-attention bottleneck, a decoder to 32-d descriptors + overlap / saliency.
# CoFF-in-Predator: input_dim 129.
name: predator
input_dim: 1
init_dim: 64             # width of the first KPConv (official first_feats_dim / 2)
num_stages: 4
voxel_size: 0.025        # official first_subsampling_dl
base_radius: 2.5         # official conv_radius
base_sigma: 2.0          # official KP_extent
kernel_size: 15
gnn_dim: 256             # official gnn_feats_dim
gnn_layers: [self, cross, self]
num_heads: 4
edge_k: 10               # official dgcnn_k
output_dim: 32           # official final_feats_dim
