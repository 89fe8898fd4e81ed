# LCD PatchNet autoencoder, CoFF's 256-d patch encoder (SPEC 6.2).
name: lcd_patchnet
embedding_size: 256  # feature size (LCD-D256)
normalize: true      # L2-normalise the features
checkpoint: null     # LCD model.pth (dict key 'patchnet') to initialise from; null = random init
