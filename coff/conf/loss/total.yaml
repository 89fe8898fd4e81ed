# The training loss L = w_c L_coarse + w_f L_fine + w_i L_img (SPEC 9; L_img only for CoFF outputs).
name: total
coarse: {name: weighted_circle}   # any loss config
fine: {name: point_nll}
point: {name: point_circle}   # not official, used when weight_point > 0
img: {name: patch_circle}
weight_coarse: 1.0                # OFF loss.weight_coarse_loss
weight_fine: 1.0                  # OFF loss.weight_fine_loss
weight_img: 1.0                   # OFF loss.weight_img_matching_loss
weight_backbone: 0.0              # not official: + a circle loss on the backbone's superpoint features (docs/results.md 3.2)
weight_point: 0.0                 # not official: + a point-level circle loss on the fine features (docs/results.md 3.3)
