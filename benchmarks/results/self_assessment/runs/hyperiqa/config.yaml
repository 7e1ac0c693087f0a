model_name: hyperiqa
model:
  name: hyperiqa
  preset: null
  target_widths:
  - 224
  - 112
  - 56
  - 28
  - 14
  hyper_channels: 112
  target_mean: 59.6681260689633
  target_std: 13.664264487714782
  preprocess:
    image_size: 192
    n_superpixels: 0
    superpixel_size: 0
    superpixel_image: false
    compactness: 10.0
    size_bins: 0
    position_bins: 0
    mean:
    - 0.485
    - 0.456
    - 0.406
    std:
    - 0.229
    - 0.224
    - 0.225
    superpixels_at: input
    superpixel_max_side: 1280
    native_frame:
    - 0
    - 0
    contrast: false
train:
  labels: runs/selfassess4/data/train.labels.parquet
  out: runs/selfassess4/runs/hyperiqa
  model: hyperiqa
  preset: null
  recipe: fast
  epochs: 20
  batch_size: 16
  lr: 0.001
  lr_min: 1.0e-05
  loss: huber
  huber_delta: 20.0
  lds: false
  lds_kernel_size: 5
  lds_sigma: 2.0
  seed: 0
  grad_clip: 1.0
  optimizer: adamw
  weight_decay: 0.05
  warmup_epochs: 1.0
  flip: true
  best_by: val_srcc
  workers: 1
  val_fraction: 0.2
  test_fraction: 0.0
  split_seed: 0
  device: cpu
  amp: false
  resume: true
  backbone_weights: null
  n_superpixels: null
  position_encoding: null
  image_size: 192
  overrides: {}
  init_output_bias: true
  standardize_target: true
  target: dqi
  detections: null
  dataset: null
  base: spanet
  saliency: residual
  inputs: image
