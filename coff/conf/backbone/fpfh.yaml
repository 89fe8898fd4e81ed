# Classical FPFH descriptors (Open3D), for the geometry-only baseline.
name: fpfh
voxel_size: 0.025
