# `coff register` / coff.register(): one pair, inference only.
# Pick a pipeline with model=... (feature_matching: classical FPFH + RANSAC; geotransformer: learned,
# needs checkpoint=...), and swap any stage by its group, e.g. estimator=svd.
defaults:
  - backbone: fpfh
  - matcher: mutual_nn
  - estimator: ransac
  - fusion: none
  - image_encoder@patch_encoder: lcd_patchnet      # the image side of CoFF models (unused by geometry-only ones)
  - image_encoder@pixel_encoder: pri3d_res50unet
  - view_selector: complement
  - patch_builder: bbox_largest
  - model: feature_matching
  - _self_

checkpoint: null        # weights for a learned model (official GeoTransformer .pth.tar, or a coff checkpoint)
device: cpu             # cpu | cuda
voxelize: true          # voxel-downsample raw input to the model's voxel size first
