# w_c circle + w_o overlap + w_s saliency (+ w_i patch loss for CoFF-in-Predator outputs).
name: predator_total
circle: {name: predator_circle}
overlap: {name: overlap_bce}
saliency: {name: saliency_bce}
img: {name: patch_circle}
weight_circle: 1.0
weight_overlap: 1.0
weight_saliency: 1.0
weight_img: 1.0
saliency_switch: true            # official: w_s = 0 until an epoch's validation recall > the threshold (re-decided every epoch)
saliency_recall_threshold: 0.3
