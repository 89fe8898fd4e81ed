# Predator's optimiser (SPEC_PREDATOR 6): SGD lr 0.005, momentum 0.98, weight decay 1e-6, ExponentialLR
# 0.95 per epoch, no clipping (a non-finite gradient skips the step).
optimizer: sgd
lr: 0.005
momentum: 0.98
weight_decay: 1.0e-6
lr_decay: 0.95
grad_clip: null
patchnet_double_step: false
lr_img: 1.0e-4
