# CPU-sized RAFT-MSF for demos and smoke training: 1,042,479 parameters.
# One training step (forward_bidirectional with grad + flipped right pair without grad, backward of
# the outputs only) at 128x416, batch 1, 2 threads: ~1.1 s with 6 iterations (~1.3-2 s with 10).
# Flat mapping of raft_msf.model.RAFTMSFConfig fields (= RAFTMSF constructor arguments).
feature_dim: 64
hidden_dim: 48
context_dim: 48
encoder_dims: [32, 48, 64]
corr_levels: 4
corr_radius: 3
alternate_corr: false
motion_corr_dims: [96, 64]
motion_state_dims: [32, 16]
motion_dim: 64
head_dims: [32, 16]
mask_dim: 64
disp_init: two_convs
disp_init_dim: 32
disp_init_grad: true
mask_detach: true
mask_init: bilinear            # release: default (PyTorch init)
upsample_padding: replicate    # release: zeros
first_lookup_raw_logit: false
sf_update_scale: 1.0           # metres per unit of the sf head's output (the release: 1)
iters: 6
mixed_precision: false
baseline: 0.54
max_disp: 0.3
