# tless_pbr: the paper's T-LESS setting (Sec. III-D / IV), for a GPU cluster (torchrun).
# ResNet-34 encoder, 256x256 zoomed-in RoI -> 128x128 masks + 16 SymCode bits, CPR head with
# 128-channel convs; one network for all 30 objects (object-specific output channels).
# Trained on BOP T-LESS PBR images (train_pbr). ImageNet weights: set model.pretrained_path to
# a local torchvision resnet34 state_dict (they are never downloaded).
# Schedule: ZebraPose/GDR-Net-like AdamW 1e-4 with cosine decay; batch 32 per GPU.
model:
  backbone: resnet34
  backbone_layers: 4
  dilated: false
  pretrained_path: null
  input_size: 256
  output_size: 128
  decoder_channels: 128
  bits: 16
  obj_conditioning: channels
  cpr_channels: 128
  cpr_fc: 256
  cpr_coords: true
  channels_last: true
  # deep_heads (cpu_small: on) stays off here: its gain was measured only at CPU budgets and 64 px
  # inputs, where the codes sit near their prior; with 256 px inputs and long schedules it is untested
  deep_heads: false
data:
  scheme: symcode
  split: train_pbr
  visib_fract_min: 0.1
  dzi_scale: 0.25
  dzi_shift: 0.25
  dzi_pad: 1.5
  color_aug: true
  occlusion_aug: 0.3
  background_aug: false
  num_workers: 8
  label_source: auto
  pre_render: 0
loss:
  mask_weight: 1.0
  code_weight: 1.0
  code_loss: l1
  code_mask: amodal
  bit_weighting: false
  rot_weight: 1.0
  trans_weight: 1.0
  pm_weight: 1.0
  pm_points: 1024
  sym_disc_step: 0.05
optim:
  optimizer: adamw
  lr: 1.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 1000
  schedule: cosine
  grad_clip: 10.0
train:
  batch_size: 32
  max_steps: 380000
  schedule_span: minutes # acts only with train.max_minutes (a cluster's wall-time slot): the cosine then fits the slot
  log_every: 100
  ckpt_every: 5000
  seed: 0
  precision: bf16
  compile: true
  device: auto
  metrics: csv
  val_every: 5000        # per-bit errors, IoU, rotation error, ADD(-S) on 256 crops of the test split
  val_split: test
  val_crops: 256
