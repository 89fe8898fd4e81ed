# L_img (SPEC 9.3): circle loss on the PatchNet features of the fused superpoint pairs (P x P, diagonal positives).
name: patch_circle
positive_margin: 0.1     # Delta_p (OFF reuses the coarse constants)
negative_margin: 1.4     # Delta_n
positive_optimal: 0.1    # O_p
negative_optimal: 1.4    # O_n
log_scale: 24.0          # gamma
positive_overlap: 0.1    # diagonal pairs with GT overlap above this are positives
