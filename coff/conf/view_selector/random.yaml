# A uniformly drawn valid view per point (SPEC 5.5).
name: random
view_order: fixed_official          # fixed_official ([first, last, middle]) | by_camera_distance (SPEC 17.9)
official_single_view_quirk: true    # SPEC 17.11: points seen by exactly one view get ones (false: that view)
seed: null                          # seed a private generator once; null = torch's global generator (as OFF)
