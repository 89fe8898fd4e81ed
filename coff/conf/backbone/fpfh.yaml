# Classical FPFH descriptors (Open3D), for the geometry-only baseline.
name: fpfh
voxel_size: 0.025
orient_normals_towards: null   # Open3D's normal signs (moving the cloud changes nothing); centroid, or [x, y, z] (e.g. the sensor)
