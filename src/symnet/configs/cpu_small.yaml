# cpu_small: a SymNet that learns in minutes on 2 CPU cores (the demo's config).
# ResNet-18 at half width truncated after layer3 (stride 16, 128 channels), 128x128 input, 32x32 output, d = 4
# bits. Why these: a prototype on this machine ran ~110 samples/s with a 64x64 input at full width
# (channels_last, batch 32, Adam 1e-3) and in 12 minutes learned only the first 3-4 code bits;
# 32x32 output keeps the decoder and the CPR cheap (CPR sees 4x4x64 after its three stride-2
# convs). Needs SymCode tables with >= 4 bits (`symnet encode --bits 4` or more: the codes are
# hierarchical, so the first 4 bits of any longer table are the same coarsest ones).
# Loss, LR, batch and conditioning below: the issue-9 experiments (BENCHMARKS.md "Learning"),
# BCE + lr 3e-3 + batch 16 + FiLM embedding beat L1 + 1e-3 + batch 32 + channels on every
# validation figure at equal samples (two training seeds, two test sets).
model:
  backbone: resnet18
  # layer4 kept (runs L4, 3,000 steps, two seeds, fresh sets 4242 / 777): bits better on 11 of 12 cells by
  # 0.002-0.012, CPR AR +0.002, ADD(-S) -0.002, at 1.28x a step: not a winner
  backbone_layers: 3
  # half of torchvision's widths (32-64-128 channels): 1.8x the steps in the same time on 2 cores.
  # Issue-9 runs W32 (10 minutes, three seeds, three fresh test sets): rotation median -3.4 / -8.5 /
  # -4.2 degrees, ADD(-S) +0.066 / +0.005 / +0.033, bits and IoU within the seed spread (+-0.02).
  # With input 128 at this width (W32i128) bits 2-3 learn further but the pose loses: fewer steps.
  # At the demo's 2 threads the gain shrinks (1.3x the steps: the data path is the same cost).
  backbone_width: 32
  dilated: false
  # the crop at 128 px (output still 32x32, stride 4): the encoder's stride-16 map is 8x8 instead of 4x4.
  # Issue-9 runs I128 (3,000 steps, two seeds, fresh sets 4242 / 777): bits 1-3 -0.030 to -0.050 on all
  # twelve, rotation -7 to -13 deg, CPR AR +0.035 on average, at 2.2x a step; in the timed demo (two seeds;
  # demo split, 4242, 777; 5,400-6,100 steps against 8,900-11,600 at 64 px): bits 1-3 -0.011 to -0.023 on all
  # twelve fresh-set cells, CPR AR -0.017 / -0.005 / +0.030 and -0.006 / +0.019 / -0.002 (even), EPnP-RANSAC
  # +0.006 (BENCHMARKS.md "The demo with a 128-px input"). A third seed: bits better on 8 of 9 cells, CPR AR
  # -0.023 / -0.023 / -0.031 with 49% of the steps (mean over three seeds -0.006). 64 px gives twice the steps
  # for the same AR.
  input_size: 128
  output_size: 32
  # 128 at this input (runs DC128i, 3,000 steps, two seeds, fresh sets 4242 / 777): bits 1-3 better on all twelve
  # cells (-0.006 to -0.014), CPR AR +0.013, but 1.44x a step; in the timed demo (seed 0, 63% of the steps) CPR AR
  # +0.006 / -0.044 / -0.020 (demo split, 4242, 777). 64 stays on CPU
  decoder_channels: 64
  # issue-9 runs T4 (10 minutes, two seeds, two fresh test sets): bits 1-3 -0.008 / -0.021 / -0.002
  # and -0.040 / -0.015 / -0.012 against d = 8, whose bits 4-8 stay at 0.44-0.49 at this budget
  # and only share the code loss and the head; pose within the seed spread. CPR on perfect maps
  # loses 3 degrees with only 3 bits informative (ORC-b3). tless_pbr keeps the paper's 16.
  bits: 4
  obj_conditioning: embedding  # FiLM + shared head; issue-9 runs E3/P1: +0.02 IoU, ADD(-S) 0.17 vs 0.13 at 600 steps
  cpr_channels: 64       # paper: 128; 64 keeps the CPU step within 20% of the bare network (benchmarks/train.py)
  cpr_fc: 256
  cpr_coords: true
  channels_last: true
  # deep supervision of the code bits on the decoder's 4x4 and 8x8 maps (loss.deep_weight). Issue-9
  # runs DS1 (1,150 steps, three seeds, three fresh test sets): bit 1 -0.022 / -0.018 / -0.025,
  # ADD(-S) +0.09 / +0.03 / +0.02, IoU and bits 2-3 within 0.01, ~3% slower a step
  deep_heads: true
  # CPR reads the maps detached: the pose losses train CPR only, the dense heads learn from their own
  # losses. Issue-9 runs DET (demo data, 3,600 steps, three seeds, three fresh sets): bits 1 / 2 -0.047 /
  # -0.049, -0.021 / -0.049, -0.021 / -0.034, but ADD(-S) +0.046 / -0.024 / -0.061 on 200 images. With
  # 2.5x the images (DETMID, data.pre_render 5000 of 500 images, the demo's): bits 1 / 2 -0.069 / -0.077
  # and -0.057 / -0.084, IoU +0.018 / +0.020, rotation +0.2 / -12.6 deg, ADD(-S) +0.005 / +0.029 against
  # the 200-image baseline. tless_pbr keeps the paper's end-to-end gradient (not measured at GPU budgets).
  cpr_detach_maps: true
  # CPR also reads each pixel's expected code-cell centre (model frame), which means the same for every
  # object, where the bits mean nothing to CPR's convolutions (the object enters only at its FC layers).
  # Not in the paper. Issue-9 runs XYZ: at 3,600 steps (two seeds, GT and jittered boxes) rotation median
  # -14.6 / -4.3 / -1.7 / -3.1 deg, ADD(-S) +0.041 / -0.045 / -0.039 / -0.019; in the demo (two seeds,
  # demo split and fresh sets 4242 / 777) CPR AR +0.023 / +0.026 and +0.011 / +0.016 / -0.004, rotation
  # -6.2 / +0.4 and -7.5 / -12.4 / -2.6 deg, ADD(-S) -0.052 / -0.005 and +0.013 / +0.025 / +0.029.
  # tless_pbr keeps the paper's input (not measured at GPU budgets).
  cpr_xyz: true
  # CPR's SITE head on its own two FC layers, with loss.trans_weight 3 below (not in the paper): CPR underfits
  # the depth at this budget, and a heavier SITE loss on the paper's shared trunk cost the rotation (TW3).
  # Issue-9 runs SPLTW3 (3,600 steps, three seeds, fresh sets 4242 / 777, GT and jittered boxes): ADD(-S)
  # +0.035 / +0.081 / +0.014 / +0.019 / +0.020 / +0.025, depth -0.037 to -0.075 d on all six, rotation
  # +0.6 deg on average; at the seed-0 demo's 4,693 steps (equal steps): CPR AR +0.031 on fresh 4242, +0.011
  # on the demo split. The split alone (SPL) is not a winner. tless_pbr keeps the paper's CPR.
  cpr_split_fc: true
data:
  scheme: symcode
  split: train_pbr
  # train on instances with at least 30% of their surface visible (validation keeps BOP's targets, 10%):
  # below that most of the amodal mask and codes are guesses of what is hidden, and at this budget they
  # cost the visible codes. Issue-9 runs VF (3,000 steps, two seeds, fresh sets 4242 / 777): CPR AR
  # +0.046 / +0.041 / +0.055 / +0.034, bit 1 -0.028, amodal IoU -0.010; with color_aug off (VFCOL, below)
  # +0.053 to +0.064 on all four. At 128 px, 0.2 (runs VF02): CPR AR +0.002, bits worse on 11 of 12, so 0.3 stays.
  # tless_pbr keeps 0.1 (not measured at GPU budgets).
  visib_fract_min: 0.3
  # DZI jitter +-10% (GDR-Net and tless_pbr: 25%). Issue-9 runs D0/D0m (demo schedule, three
  # seeds, three fresh test sets): at GT boxes ADD(-S) +0.02 / +0.04 / +0.015, IoU +0.01 on each;
  # on boxes jittered 10% ADD(-S) 0 / +0.04 / -0.07; jittered 25% -0.035 / -0.044 / -0.025
  # (BENCHMARKS "A milder DZI jitter"). Tuned for GT or tight boxes (the demo); for a detector's
  # looser boxes set 0.25 back.
  dzi_scale: 0.1
  dzi_shift: 0.1
  # crops 1.2x the visible box instead of GDR-Net's 1.5: the object covers ~1.6x the output pixels.
  # Issue-9 runs DP12 (500 images, 3,600 steps, two seeds, two fresh sets, against TF8): bits 1-3
  # -0.033 / -0.013 / -0.024 and -0.041 / -0.058 / -0.021, rotation median -6.9 / -20.7 deg, ADD(-S)
  # -0.010 / +0.073 at GT boxes; with boxes jittered 10%: rotation -10.4 / -21.7 deg, ADD(-S)
  # +0.080 / +0.044. tless_pbr keeps 1.5 (not measured at GPU budgets or with a detector's boxes).
  dzi_pad: 1.2
  # no colour augmentation: the demo's test images come from the same renderer, and at this budget its
  # brightness / contrast / saturation jitter hides the shading the codes are read from. Issue-9 runs COL
  # (as VF above): CPR AR +0.021 / +0.028 / +0.039 / +0.046, bit 1 -0.019; with VF (VFCOL) +0.060 on
  # average; in the timed demo (three seeds; demo split, fresh 4242, fresh 777) +0.013 to +0.040 on all
  # nine, means 0.284 / 0.345 / 0.319 against 0.253 / 0.314 / 0.296 (BENCHMARKS.md "The demo with VFCOL").
  # For real photos turn it back on (data.color_aug=true; tless_pbr has it): half its ranges (COLM,
  # the README's example) were even with none in the demo (two seeds: CPR AR -0.003 on average).
  color_aug: false
  occlusion_aug: 0.0
  num_workers: 0
  label_source: auto
  # crop once into memory: no GL in the training process, fast epochs. 5000: ten crops of each of the
  # demo's 500 images (DETMID above; 200 images over-fit: training-batch bit 1 0.19-0.24 against 0.38)
  pre_render: 5000
loss:
  mask_weight: 1.0
  code_weight: 1.0
  code_loss: bce          # issue-9 ladder rung 0 (600 steps): bit 1 0.33 -> 0.27, bit 2 0.25 -> 0.24 (BENCHMARKS "Learning")
  code_mask: amodal
  deep_weight: 1.0        # DS3 (weight 3): bit 1 -0.031 on seed 0 but -0.003 on seed 1, the IoU -0.006 on both
  rot_weight: 1.0
  trans_weight: 3.0       # with model.cpr_split_fc (runs SPLTW3); alone (TW3) the rotation paid for the depth
  pm_weight: 1.0
  pm_points: 256
  sym_disc_step: 0.1
  # teacher forcing: each sample's CPR reads the GT maps with this probability (with cpr_detach_maps
  # the dense heads learn the same either way). Issue-9 runs TFD / TF8 / TF10 (500 images, 3,600 steps):
  # 0.5: rotation median -17 / +1 / -17 deg, ADD(-S) +0.061 / +0.030 / +0.038 (three seeds, three fresh
  # sets); 0.8: rotation -30 / -8 deg, ADD(-S) +0.066 / +0.020 (two seeds); 1.0 (never the predicted
  # maps) collapses: ADD(-S) 0.000 / 0.010, CPR then misreads the soft predicted maps of a test crop.
  # A schedule 1.0 -> 0.5 instead (loss.cpr_gt_maps_end, runs TFS, two seeds): rotation +4.7 / +5.1 deg,
  # ADD(-S) -0.005 / -0.010, so constant it stays. With the 128-px input (runs TF05 / TF09, 3,000 steps, two
  # seeds, two fresh sets): 0.5 rotation +5.6 deg, CPR AR -0.005; 0.9 CPR AR +0.008, worse on two of four: 0.8 stays.
  cpr_gt_maps: 0.8
  # teacher forcing of what the image shows only: the GT visible mask and visible bits, the predicted amodal mask
  # and hidden bits. CPR reads an occluded crop's depth from the amodal mask, and taught on GT ones it misread the
  # predicted ones (|dz| 1.2 d below visible fraction 0.5). Issue-9 runs TVIS (3,000 steps, four seeds, fresh sets
  # 4242 / 777): CPR AR +0.018 on average (six of eight higher), rotation -2.0 deg, ADD(-S) even (-0.006); in the
  # timed demo (seed 0, against today's run of the old default) CPR AR +0.005 / +0.000 / +0.015, EPnP-RANSAC
  # -0.042 / -0.002 / -0.008 (BENCHMARKS.md "TVIS in the timed demo"). tless_pbr keeps all (not measured at GPU budgets).
  cpr_gt_maps_region: visible
  # a crop of the mixture object (obj 4: a cylinder whose knob alone breaks the body's turns and flip)
  # that shows fewer than 4 GT pixels of the knob's own codes takes the body's symmetries in the pose
  # losses. With the annotation's alone CPR hedged between the poses such a crop cannot tell apart: its
  # R6d columns for obj 4 had norms 0.20-0.29 (others 0.94-1.0), the axis 21-28 deg off even with the
  # knob in view. Issue-9 runs HP (3,000 steps, two seeds, fresh sets 4242 / 777): R6d norms 0.81-0.87,
  # obj 4's axis 11-16 deg off where the knob shows, obj 4's AR +0.051 / +0.022 / +0.051 / +0.240,
  # ADD(-S) +0.061 / 0.000 / +0.015 / +0.010; the AR of all objects +0.007 / +0.009 / -0.027 / +0.013
  # (the other objects' seed noise). tless_pbr keeps it off (not measured at GPU budgets).
  hidden_part_px: 4
optim:
  optimizer: adam
  lr: 3.0e-3              # rung 0 (600 steps): bit 1 0.33 -> 0.28, bit 2 0.25 -> 0.22
  weight_decay: 0.0
  warmup_steps: 50
  schedule: cosine
  grad_clip: 10.0
train:
  batch_size: 16         # twice the steps in the same time; P1 vs P0 (same samples): bits 1-3 0.44/0.37/0.40 vs 0.47/0.39/0.42
  # a cap: with max_minutes (the demo) the cosine spans the steps that fit (schedule_span). 12000 since the data
  # path and fused Adam gave 1.3-1.4x the steps a second (BENCHMARKS "Training"): the demo could exceed 6000
  max_steps: 12000
  schedule_span: minutes # issue-9 runs S0/S1: an annealed cosine vs one stopped at 38%: IoU +0.02, ADD(-S) 2x
  log_every: 20
  ckpt_every: 500
  seed: 0
  precision: fp32
  compile: false
  device: cpu
  metrics: csv
  val_every: 500         # ~2 s per validation on 2 cores: the demo report's bit-error curves
  val_split: test
  val_crops: 256
  ema_decay: null        # issue-9 runs EMA (decays 0.99-0.999, two seeds): no gain, the cosine already anneals
