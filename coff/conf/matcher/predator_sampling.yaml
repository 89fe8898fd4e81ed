# Predator's test-time matching (SPEC_PREDATOR 5): N points per cloud drawn by overlap x saliency,
# each sampled src point matched to the sampled ref point with the nearest descriptor.
name: predator_sampling
num_points: 5000         # the README's headline setting (the official script's default is 1000)
seed: 0                  # official setup_seed(0)
