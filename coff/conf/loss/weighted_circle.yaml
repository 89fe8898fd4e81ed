# L_coarse (SPEC 9.1-9.2): overlap-aware circle loss on the superpoint features.
name: weighted_circle
positive_margin: 0.1     # Delta_p
negative_margin: 1.4     # Delta_n
positive_optimal: 0.1    # O_p
negative_optimal: 1.4    # O_n
log_scale: 24.0          # gamma
positive_overlap: 0.1    # node pairs with GT overlap above this are positives (0 = negatives)
on_fused: true           # true: the features with fused rows written in (OFF, SPEC 17.3); false: pre-fusion (paper)
