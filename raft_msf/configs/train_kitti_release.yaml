# The released RAFT-MSF training recipe (Bayrambai/raft-msf scripts/train_monosf_selfsup_kitti_raw.sh, main.py,
# core/, augmentations.py, datasets/kitti_raw_monosf.py, losses.py; REFERENCE.md §3-§8): the release's data,
# augmentation (its sampling grid: augmentation.geometry), flips (flip_convention: c_x -> W - c_x), model, loss,
# optimiser, schedule, iterations and precision. What raft_msf cannot make identical (random streams,
# best-checkpoint selection, fp16 rounding inside the update block) is listed in the README's "release vs
# recommended" table.
# The project's recommended recipe is train_kitti_selfsup.yaml.
#
# Global batch 8 = 4 processes x 2: the released checkpoint's names start with "_model.module.", i.e. it was
# saved from the release's DistributedDataParallel run, whose only documented launch is the script's commented
# 4-GPU line (torch.distributed.launch --nproc_per_node=4, --batch_size=2):
#   torchrun --standalone --nproc_per_node=4 -m raft_msf.train --config raft_msf/configs/train_kitti_release.yaml \
#       data.root=/data/kitti_raw output_dir=runs/kitti_release
# On one GPU: grad_accum_steps=4 (the same global batches; batch norm and the loss balancing per micro-batch of 2,
# as per process in the release). The script's active single-process line instead trains batch 2 in file order
# (no sampler, no shuffle): 12,900 steps per epoch, 799,800 steps, milestones x 12,900 - not reproduced here
# (raft_msf always shuffles).
#
# 25,801 training pairs / 8 = 3,225 steps per epoch (DistributedSampler pads to 4 x 6,451, drop_last: 3,225);
# 62 epochs = 199,950 steps. The release halves the lr after epochs 23, 39, 47, 54 (MultiStepLR stepped per epoch);
# here the scheduler steps once per optimizer step, so the milestones are those epochs x 3,225 steps.
data:
  root: data/kitti_raw               # KITTI raw root (date folders); set on the command line: data.root=...
  split_file: kitti_train.txt        # the release's datasets/index_txt/kitti_train.txt (25,801 pairs); relative: under root
  val_split_file: kitti_valid.txt    # datasets/index_txt/kitti_valid.txt (1,684 pairs): self-supervised loss per epoch
  image_ext: jpg                     # the release reads the png -> jpg copies (MonoDepth's convention, REFERENCE.md §6.1)
  crop_size: [370, 1224]             # dataset-level random crop, then the augmentation resizes to 256x832
  flip_prob: 0.5                     # view-swapping horizontal flip
  on_error: raise
  num_workers: 12
  val_batch_size: 1                  # --batch_size_val=1
augmentation:                        # Augmentation_SceneFlow (photometric=True) and Augmentation_Resize_Only
  enabled: true
  output_size: [256, 832]
  scale_range: [0.93, 1.0]
  max_translation: 0.07
  photometric_prob: 0.5              # one coin per batch
  gamma_range: [0.8, 1.2]
  brightness_range: [0.5, 2.0]
  color_range: [0.8, 1.2]
  photometric_per_sample: false
  exact_corners: false
  geometry: release                  # the release's grid: images sampled at (W-1)/W of where its K says (0-1 px lag)
model: model_release.yaml            # the released model's behaviour (load_config("release"))
loss:                                # Loss_SceneFlow_SelfSup of the release (losses.py)
  ssim_weight: 0.85
  disp_smooth_weight: 0.1
  sf_points_weight: 0.2
  sf_smooth_weight: 200.0
  sf_consistency_weight: 0.0
  smooth_beta: 10.0
  gamma: 0.8
  per_iteration_smooth_divisor: true # smoothness of iteration i divided by 2^i
  baseline: 0.54
  use_occlusion: true
  smooth_reference_width: null
  sf_photometric: ssim_l1
  balance: max
  sf_image_scales: 1
  stereo_shift: width_minus_one      # stereo reconstruction shifted by d * (W - 1)
  out_of_image: zero                 # matches outside the other image: zeroed samples, kept in the means
  splat_rule: release                # Self-Mono-SF's forward-warp kernel for the occlusion masks
optim:                               # Adam (amsgrad off), lr 1e-4, MultiStepLR gamma 0.5
  lr: 1.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0
  schedule: multistep
  warmup_steps: 0
  milestones: [74175, 125775, 151575, 174150]
  lr_gamma: 0.5
  grad_clip: 1.0                     # clip_grad_norm_(all parameters, 1.0) after the GradScaler's unscale
iters: 10                            # --iters 10
batch_size: 2                        # per process (--batch_size=2)
grad_accum_steps: 1
total_steps: 199950                  # 62 epochs x 3,225
mixed_precision: fp16                # --mixed_precision=True: GradScaler + float16 autocast (CUDA only)
passes: per_direction                # one run_raft per direction and view: batch norm per call's batch of B
flip_convention: release             # flipped images (dataset flip, right-view passes) get c_x' = W - c_x
ddp_find_unused_parameters: true     # the release's DDP setting; the detached init head gets no gradient
checkpoint_every: 3225               # once per epoch, as the release saves
keep_checkpoints: 3
val_every: 3225                      # validation once per epoch
log_every: 50
seed: 1                              # --seed 1 (the release seeds python 1, numpy 2, torch 3, cuda 4)
output_dir: runs/kitti_release
device: auto
