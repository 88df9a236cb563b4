# The released RAFT-MSF, behaviour for behaviour (Bayrambai/raft-msf models/raft_sf.py, update.py; REFERENCE.md §3):
# load_config("release"). raft_msf.weights.convert_released_checkpoint builds this preset, and
# tests/model/test_release_forward.py pins it against an independent model of the release's run_raft
# (every iteration's full-resolution disparity and scene flow, border included).
# Not stored: the release's unused sf_head (298,499 parameters, never called in forward). 5,743,871 parameters.
# Not the project's recommended model: that is model_raft_msf.yaml (the differences are listed in the README).
# Flat mapping of raft_msf.model.RAFTMSFConfig fields (= RAFTMSF constructor arguments).
feature_dim: 256
hidden_dim: 128
context_dim: 128
encoder_dims: [64, 96, 128]
corr_levels: 4
corr_radius: 4
alternate_corr: false
motion_corr_dims: [256, 192]
motion_state_dims: [128, 64]
motion_dim: 128
head_dims: [64, 32]
mask_dim: 256
disp_init: two_convs           # disp_head: conv3x3 256->128, LeakyReLU(0.1), conv3x3 128->1 on fmap1
disp_init_dim: 128
disp_init_grad: false          # run_raft detaches disp before every update: the init head never trains
mask_detach: true              # mask head on net.detach(), without RAFT's 0.25
mask_init: default             # PyTorch's default init of the mask head
upsample_padding: zeros        # convex upsampling: F.unfold(padding=1), zeros outside the grid
first_lookup_raw_logit: true   # first lookup projects with logit * 0.3 (no sigmoid)
sf_update_scale: 1.0           # each update adds the sf head's output, in metres
iters: 10                      # --iters 10 in the training and evaluation scripts
mixed_precision: false         # the evaluation run (training: train_kitti_release.yaml's fp16)
baseline: 0.54
max_disp: 0.3
