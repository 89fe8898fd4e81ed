# 3DMatch / 3DLoMatch / *_planar in OFF's layout (SPEC 2.1): views [first, last, middle] of each .info.txt.
# The paper's augmentation (SPEC 17.6-17.8): aug_rotation: axis_angle, aug_noise: gaussian, aug_scale: [0.9, 1.1].
name: threedmatch
root: data/3DMatch             # holds metadata/, data/, image/
benchmark: 3DMatch             # 3DMatch | 3DLoMatch | 3DMatch_planar | 3DLoMatch_planar | train | val (reads metadata/<benchmark>.pkl)
source: auto                   # auto (pkl if present, else gt.log) | pkl | gt_log
metadata: null                 # explicit metadata .pkl (GeoTransformer or Predator format) instead of metadata/<benchmark>.pkl
split: test                    # source gt_log: fragments under data/<split>/<scene>/
point_limit: null              # random crop above this many points (OFF: 30000 for training, null at test)
pixel_features: true           # load the precomputed img_feats of each fragment's .npz
views: true                    # attach each fragment's RGB-D views (needed for image patches)
num_images: 3                  # views per fragment: 1-5, the official sets ([first, last, middle] for 3)
check_depth: true              # reject depth images whose values cannot be millimetres (e.g. stored in metres)
augment: false                 # training augmentation (SPEC 3.2)
aug_rotation: euler_zyx        # euler_zyx (OFF: ZYX Euler angles in [0, 2pi)) | axis_angle (paper)
aug_rotation_factor: 1.0       # angles in [0, 2pi / factor)
aug_noise: uniform             # uniform (OFF: (U[0,1) - 0.5) * scale) | gaussian (paper: sigma = scale)
aug_noise_scale: 0.005         # metres
aug_scale: null                # [low, high] random scaling of both clouds (paper: [0.9, 1.1]); null = none (OFF)
seed: 7351                     # crops and augmentations are seeded per (seed, epoch, pair index)
subset: {pairs: null, stride: 1, planar_min: null, planar_max: null, limit: null}   # only some pairs (coff/data/subset.py), e.g. subset.stride=5
