# One RGB patch per superpoint from the view with the largest neighbourhood box (SPEC 6.1).
name: bbox_largest
patch_size: 64       # output patches are patch_size x patch_size (PIL bicubic resize)
min_size: 10         # both box sides need at least this many pixels, else the view is unusable
color_size: null     # [W, H]: resize colour first (OpenCV INTER_AREA, K scaled); ScanNet++: [640, 480]
