# Weighted Procrustes on all correspondences.
name: svd
