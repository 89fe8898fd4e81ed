# Mean of the valid views' features, the official "average" (OFF's choice for ScanNet++; SPEC 5.5).
name: mean
view_order: fixed_official    # fixed_official ([first, last, middle]) | by_camera_distance (SPEC 17.9)
