# Light U-Net pixel encoder (3.5 M parameters) with the Res50-UNet's contract, for CPU training.
name: small_unet
out_channels: 128             # channels of the (C, 120, 160) feature map
widths: [32, 64, 128, 256]    # channels of the stem and of the three encoder stages
checkpoint: null              # a saved state dict; null = random init
