# The project's recommended RAFT-MSF at the released size (without the unused sf_head): 5,743,871 parameters.
# NOT the release: the switches marked "release:" differ from the authors' code (docs/flow_learning.md measures
# why). The release, behaviour for behaviour, is model_release.yaml (load_config("release")); the README's
# "release vs recommended" table lists every difference.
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
disp_init: two_convs
disp_init_dim: 128
disp_init_grad: true           # release: false (the init head is detached and never trains)
mask_detach: true
mask_init: bilinear            # release: default (PyTorch init)
upsample_padding: replicate    # release: zeros
first_lookup_raw_logit: false  # release: true (the first lookup uses logit * 0.3 without the sigmoid)
sf_update_scale: 1.0           # metres per unit of the sf head's output (the release: 1)
iters: 10
mixed_precision: false
baseline: 0.54
max_disp: 0.3
