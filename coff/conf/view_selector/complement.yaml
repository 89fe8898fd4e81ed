# Lowest-index valid view per point (OFF's choice for 3DMatch and IndoorLRS; SPEC 5.5).
name: complement
view_order: fixed_official    # fixed_official ([first, last, middle]) | by_camera_distance (SPEC 17.9)
