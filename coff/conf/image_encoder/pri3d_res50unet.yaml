# Pri3D Res50-UNet, CoFF's frozen 128-d pixel-wise image encoder (SPEC 5.1).
name: pri3d_res50unet
out_channels: 128       # channels of the (C, 120, 160) feature map
bn_mode: batch_stats    # batch_stats (official: per-image BatchNorm statistics, SPEC 17.21) | running_stats
checkpoint: null        # resnet_50_pri3d.pth (state dict under 'model', 'backbone.' prefix); null = random init
