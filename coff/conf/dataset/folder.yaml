# Your own scans: fragments + a pairs file (+ optional RGB-D views); layout and example in docs/datasets.md.
# The paper's augmentation (SPEC 17.6-17.8): aug_rotation: axis_angle, aug_noise: gaussian, aug_scale: [0.9, 1.1].
name: folder
root: ???                      # the folder holding pairs.csv, fragments/ and (optional) cameras/
pairs: pairs.csv               # CSV: ref,src[,overlap][,t00..t33] (4x4 src->ref ground truth, row-major; optional)
fragments: fragments           # folder of .ply / .pcd / .npy / .npz / .pth fragments, relative to root
cameras: cameras               # folder of <fragment name>.json camera files (used with views: true)
point_limit: null              # random crop above this many points
voxel_size: null               # voxel-downsample every fragment first (metres; not with pixel_features)
pixel_features: false          # use the img_feats of .npz fragments (from coff extract-pixel-features)
views: false                   # attach cameras/<name>.json of every fragment (needed for image-based models)
check_depth: true              # reject depth images whose values cannot be 1/depth_scale metres
augment: false                 # training augmentation (SPEC 3.2; needs the ground truth of every pair)
aug_rotation: euler_zyx        # euler_zyx (OFF) | axis_angle (paper)
aug_rotation_factor: 1.0       # angles in [0, 2pi / factor)
aug_noise: uniform             # uniform (OFF) | gaussian (paper)
aug_noise_scale: 0.005         # metres
aug_scale: null                # [low, high] random scaling of both clouds; null = none
seed: 7351                     # crops and augmentations are seeded per (seed, epoch, pair index)
subset: {pairs: null, stride: 1, planar_min: null, planar_max: null, limit: null}   # only some pairs (coff/data/subset.py), e.g. subset.stride=5
