# Local-to-global registration (SPEC 8.7); needs the geotransformer matcher's patch grouping.
name: lgr
acceptance_radius: 0.1
correspondence_threshold: 3
num_refinement_steps: 5
correspondence_limit: null
# The success rule of LGR models (GeoTransformer, CoFF), calibrated on the synthetic val pairs for
# precision >= 0.98 (docs/results.md 5); the official code has none (every estimate is a "success").
min_inliers: 100
min_inlier_ratio: 0.18
