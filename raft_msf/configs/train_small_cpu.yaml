# CPU demo: the small model on the synthetic KITTI-format world, a few hundred steps in minutes on 2 cores.
#   raft-msf make-synthetic data/synthetic           (128x416 images; writes data/synthetic/raw/train_files.txt)
#   raft-msf train --config raft_msf/configs/train_small_cpu.yaml
# Same recipe as train_kitti_selfsup.yaml, scaled down: small model, 64x208 training resolution, 4 iterations.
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
optim:
  lr: 2.0e-4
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
