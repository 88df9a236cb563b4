# RAFT-MSF self-supervised training on KITTI raw: the project's recommended recipe at the paper's scale.
# NOT the release: the lines marked "release:" differ from the authors' code, and the README's "release vs
# recommended" table lists every difference with its reason. The release's recipe, exactly where raft_msf can
# reproduce it, is train_kitti_release.yaml (with model_release.yaml).
# Data, augmentation, optimiser, schedule, iterations and precision are the release's (REFERENCE.md §8).
#
# Global batch 8 = 4 GPUs x 2 per GPU (the release's commented 4-GPU DDP launch):
#   torchrun --standalone --nproc_per_node=4 -m raft_msf.train --config raft_msf/configs/train_kitti_selfsup.yaml \
#       data.root=/data/kitti_raw output_dir=runs/kitti_selfsup
# On one GPU keep the global batch with grad_accum_steps=4 (same batches, see raft_msf/train/distributed.py).
#
# 25,801 training pairs / 8 = 3,225 steps per epoch; 62 epochs = 199,950 steps (~200k).
# The release halves the lr at epochs [23, 39, 47, 54]; here the scheduler steps once per optimizer step, so the
# milestones are those epochs x 3,225 steps.
data:
  root: data/kitti_raw               # KITTI raw root (date folders); set on the command line: data.root=...
  split_file: train_files.txt        # Self-Mono-SF KITTI split (train); relative paths are looked up under root
  val_split_file: null               # e.g. valid_files.txt: self-supervised loss on the validation split
  crop_size: [370, 1224]             # dataset-level random crop (then augmentation resizes to 256x832)
  flip_prob: 0.5
  image_ext: auto                    # png preferred where both exist (release: jpg)
  on_error: raise
  num_workers: 12
augmentation:
  enabled: true
  output_size: [256, 832]
  scale_range: [0.93, 1.0]
  max_translation: 0.07
  photometric_prob: 0.5
model: model_raft_msf.yaml           # the recommended model at the released size (release: model_release.yaml)
loss:
  ssim_weight: 0.85
  disp_smooth_weight: 0.1
  sf_points_weight: 0.2
  sf_smooth_weight: 200.0
  gamma: 0.8
  per_iteration_smooth_divisor: false  # release: true (the smoothness of iteration i divided by 2^i)
  baseline: 0.54
  stereo_shift: width                # release: width_minus_one (stereo shift d * (W - 1))
  out_of_image: exclude              # release: zero (out-of-image matches zeroed and averaged)
  splat_rule: per_tap                # release: release (Self-Mono-SF's forward-warp kernel)
optim:
  lr: 1.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0
  milestones: [74175, 125775, 151575, 174150]
  lr_gamma: 0.5
  grad_clip: 1.0                     # global L2 norm, after the AMP unscale
iters: 10                            # GRU iterations in training (and in evaluation)
batch_size: 2                        # per process
grad_accum_steps: 1
total_steps: 200000
mixed_precision: fp16                # the release's GradScaler + autocast (CUDA); bf16 on CPU
passes: batched                      # both directions as one batch of 2B (release: per_direction)
checkpoint_every: 5000
keep_checkpoints: 3
val_every: 0
log_every: 50
seed: 1
output_dir: runs/kitti_selfsup
device: auto
