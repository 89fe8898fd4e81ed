# Adam with coupled weight decay, x lr_decay after every epoch (GeoTransformer / CoFF, SPEC 10).
optimizer: adam
lr: 1.0e-4
momentum: 0.0                # SGD only
weight_decay: 1.0e-6
lr_decay: 0.95               # x0.95 after every epoch (ExponentialLR)
grad_clip: 10.0              # max gradient norm; null: no clipping
patchnet_double_step: false  # official CoFF: a second Adam over PatchNet, stepped every iteration (SPEC 17.22)
lr_img: 1.0e-4
