# KPConv-FPN (SPEC 4); GeoTransformer 3DMatch widths. CoFF: input_dim 129, init_dim 256.
name: kpconv_fpn
input_dim: 1
init_dim: 64
output_dim: 256
num_stages: 4
voxel_size: 0.025
base_radius: 2.5
base_sigma: 2.0
kernel_size: 15
group_norm: 32
