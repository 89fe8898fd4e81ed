# ScanNet++ in OFF's layout (SPEC 2.3): 1920x1440 colour, 256x192 depth, views [first, last, middle].
# The paper's augmentation (SPEC 17.6-17.8): aug_rotation: axis_angle, aug_noise: gaussian, aug_scale: [0.9, 1.1].
name: scannetpp
root: data/ScanNetpp           # holds metadata/, data/, image/
benchmark: ScanNetpp_test      # ScanNetpp_test | ScanNetpp_test_planar (reads metadata/<benchmark>.pkl)
source: auto                   # auto (pkl if present, else gt.log) | pkl | gt_log
metadata: null                 # explicit metadata .pkl (GeoTransformer or Predator format) instead of metadata/<benchmark>.pkl
split: test                    # source gt_log: fragments under data/<split>/<scene>/
point_limit: 30000             # crop above this many points, valid-feature points first (OFF test: 30000, SPEC 17.25)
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
crop_bug: false                # true: OFF's crop, which misaligns img_feats with the points (SPEC 3.1)
subset: {pairs: null, stride: 1, planar_min: null, planar_max: null, limit: null}   # only some pairs (coff/data/subset.py), e.g. subset.stride=5
