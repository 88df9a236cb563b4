# CPU demo: the small model on the synthetic KITTI-format world, a few hundred steps in minutes on 2 cores.
#   raft-msf make-synthetic data/synthetic           (128x416 images; writes data/synthetic/raw/train_files.txt)
#   raft-msf train --config raft_msf/configs/train_small_cpu.yaml
# Scaled down from train_kitti_selfsup.yaml (small model, 64x208 training resolution, 4 iterations), with the CPU
# recipe of docs/flow_learning.md: the loss switches below and a higher learning rate.
data:
  root: data/synthetic/raw
  split_file: train_files.txt
  val_split_file: null
  crop_size: null                    # synthetic frames are already small
  flip_prob: 0.5
  num_workers: 1
augmentation:
  enabled: true
  output_size: [64, 208]             # half of the 128x416 synthetic frames
model: model_small.yaml
loss:                                # the CPU recipe (docs/flow_learning.md); the paper's loss: train_kitti_selfsup.yaml, the release's: train_kitti_release.yaml
  smooth_reference_width: 832        # smoothness at the paper's balance for this width: x (W/832)^2
  sf_consistency_weight: 1.0         # forward-backward scene-flow consistency: no direction-blind motion
  balance: none                      # L_D + L_S (the paper max-balances them)
optim:
  lr: 4.0e-4
  milestones: [200, 260]
  lr_gamma: 0.5
  grad_clip: 1.0
iters: 4
batch_size: 2
grad_accum_steps: 1
total_steps: 300
mixed_precision: none
checkpoint_every: 100
keep_checkpoints: 2
log_every: 10
seed: 1
output_dir: runs/small_cpu
device: cpu
num_threads: 2
