# Predator's circle loss on the point descriptors (SPEC_PREDATOR 4.3).
name: predator_circle
positive_radius: 0.0375  # pos_radius: positives closer than this; correspondences closer than it - 1 mm are used
safe_radius: 0.1         # negatives farther than this
positive_margin: 0.1
negative_margin: 1.4
positive_optimal: 0.1
negative_optimal: 1.4
log_scale: 16.0          # what the official code runs (its config's 24 is never passed, discrepancy 1)
max_points: 256          # correspondences drawn per pair
