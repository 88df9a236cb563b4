# Mutants for tests/mutation/mutate.py: plausible one-line bugs, each with the tests meant to catch it.
#
# Fields: id; file (repository-relative); original (an exact snippet, found exactly once in the
# file); replacement; tests (pytest paths or node ids, repository-relative); note (what the bug
# is); optional timeout (seconds); optional equivalent: true for a mutant that no test can kill
# because it does not change behaviour (its note says why; it is reported, not scored).
# tests/mutation/test_mutants_listed.py checks that every snippet still occurs exactly once: when
# the code changes, refresh the snippet (python tests/mutation/mutate.py --list shows STALE ones).
# The first six are the bugs the suite let through at baea46f (issue 30).
mutants:
  # ---- the six survivors of issue 30 -------------------------------------------------------
  - id: recurrence_lookup_ignores_sf
    file: raft_msf/model/raft_msf.py
    original: "coords, flow8 = project_scene_flow(disp_lookup, sf, K8, cfg.baseline)"
    replacement: "coords, flow8 = project_scene_flow(disp_lookup, sf * 0, K8, cfg.baseline)"
    tests: [tests/model/test_golden_recurrence.py]
    note: the 1/8 lookup ignores the current scene flow (RAFT's iterative refinement broken)
  - id: predict_flip_not_flipped_back
    file: raft_msf/inference.py
    original: "disp_r, sf_r = flip_back(out.disp[-1][b:], out.sf[-1][b:])"
    replacement: "disp_r, sf_r = out.disp[-1][b:], out.sf[-1][b:]"
    tests: [tests/model/test_inference.py]
    note: predict blends the flipped pass without flipping it back
  - id: predict_flip_unflipped_K
    file: raft_msf/inference.py
    original: "K_flip = flip_intrinsics(K_net, net_size[1], flip_convention)"
    replacement: "K_flip = K_net"
    tests: [tests/model/test_inference.py]
    note: the flipped pair runs with the unflipped intrinsics
  - id: convert_refuses_bare_state_dict
    file: raft_msf/weights.py
    original: "    if others or not ckpt:\n"
    replacement: "    if others or ckpt:\n"
    tests: [tests/model/test_weights.py]
    note: convert_released_checkpoint refuses a bare state-dict .ckpt
  - id: convert_keeps_flow_head
    file: raft_msf/weights.py
    original: '_DROP = (re.compile(r"^sf_head\."), re.compile(r"^update_block\.flow_head\."), re.compile(r"\.norm3\."))'
    replacement: '_DROP = (re.compile(r"^sf_head\."), re.compile(r"\.norm3\."))'
    tests: [tests/model/test_weights.py]
    note: the release's leftover update_block.flow_head keys are no longer dropped
  - id: checkpoint_latest_before_file
    file: raft_msf/train/checkpoint.py
    original: "    with atomic_path(path) as tmp:\n        torch.save(payload, tmp)\n    atomic_write_text(directory / LATEST_POINTER, path.name + \"\\n\")\n"
    replacement: "    atomic_write_text(directory / LATEST_POINTER, path.name + \"\\n\")\n    with atomic_path(path) as tmp:\n        torch.save(payload, tmp)\n"
    tests: [tests/train/test_checkpoint.py]
    note: the latest pointer is written before the checkpoint file (two lines swapped)

  # ---- the recurrence (raft_msf/model) -----------------------------------------------------
  - id: recurrence_lookup_at_unmoved_grid
    file: raft_msf/model/raft_msf.py
    original: "corr = corr_fn(coords.detach(), channels_last=True) if channels_last else corr_fn(coords.detach())"
    replacement: "corr = corr_fn((coords - flow8).detach(), channels_last=True) if channels_last else corr_fn((coords - flow8).detach())"
    tests: [tests/model/test_golden_recurrence.py]
    note: the lookup coordinates are never updated (always the pixel grid)
  - id: recurrence_sf_update_scale_ignored
    file: raft_msf/model/raft_msf.py
    original: "sf = sf + cfg.sf_update_scale * delta_sf.float()"
    replacement: "sf = sf + delta_sf.float()"
    tests: [tests/model/test_golden_recurrence.py]
    note: sf_update_scale ignored
  - id: recurrence_sigmoid_dropped
    file: raft_msf/model/raft_msf.py
    original: "return torch.sigmoid(logit) * self.config.max_disp"
    replacement: "return logit * self.config.max_disp"
    tests: [tests/model/test_golden_recurrence.py]
    note: disparity = logit * max_disp (the sigmoid dropped)
  - id: recurrence_K8_unscaled
    file: raft_msf/model/raft_msf.py
    original: "K8 = scale_intrinsics(K, w8 / width, h8 / height)"
    replacement: "K8 = K"
    tests: [tests/model/test_golden_recurrence.py]
    note: the 1/8 projection uses the full-resolution intrinsics
  - id: recurrence_init_head_gradient_dropped
    file: raft_msf/model/raft_msf.py
    original: "base = disp_logit if (itr == 0 and cfg.disp_init_grad) else logit_in"
    replacement: "base = logit_in"
    tests: [tests/model/test_golden_recurrence.py]
    note: disp_init_grad ignored (the init head never gets a gradient)
  - id: recurrence_sf_state_not_detached
    file: raft_msf/model/raft_msf.py
    original: "            sf = sf.detach()\n"
    replacement: "            sf = sf\n"
    tests: [tests/model/test_golden_recurrence.py]
    note: the scene-flow state is not detached between iterations
  - id: recurrence_logit_state_not_detached
    file: raft_msf/model/raft_msf.py
    original: "logit_in = disp_logit.detach()"
    replacement: "logit_in = disp_logit"
    tests: [tests/model/test_golden_recurrence.py]
    note: the disparity state is not detached between iterations
  - id: recurrence_update_fed_fraction
    file: raft_msf/model/raft_msf.py
    original: "net, context, corr, flow8.detach(), logit_in, sf, output, channels_last)"
    replacement: "net, context, corr, flow8.detach(), disp_lookup, sf, output, channels_last)"
    tests: [tests/model/test_golden_recurrence.py]
    note: the motion encoder sees sigmoid(logit) * 0.3 instead of the logit (REFERENCE.md 3.6 item 5)
  - id: recurrence_upsample_logit
    file: raft_msf/model/raft_msf.py
    original: "up = upsample(torch.cat([self._disp_fraction(disp_logit), sf], dim=1), mask, DOWNSAMPLE, pad)"
    replacement: "up = upsample(torch.cat([disp_logit, sf], dim=1), mask, DOWNSAMPLE, pad)"
    tests: [tests/model/test_golden_recurrence.py]
    note: the logit is upsampled instead of the disparity
  - id: recurrence_hidden_state_relu
    file: raft_msf/model/raft_msf.py
    original: "net = torch.tanh(net)"
    replacement: "net = torch.relu(net)"
    tests: [tests/model/test_golden_recurrence.py]
    note: the initial hidden state through relu instead of tanh
  - id: recurrence_context_tanh
    file: raft_msf/model/raft_msf.py
    original: "inp = torch.relu(inp)"
    replacement: "inp = torch.tanh(inp)"
    tests: [tests/model/test_golden_recurrence.py]
    note: the context features through tanh instead of relu
  - id: recurrence_first_lookup_switch_swapped
    file: raft_msf/model/raft_msf.py
    original: "if itr == 0 and cfg.first_lookup_raw_logit:"
    replacement: "if itr == 0 and not cfg.first_lookup_raw_logit:"
    tests: [tests/model/test_golden_recurrence.py]
    equivalent: true
    note: >-
      equivalent: the scene flow is zero at the first lookup, so its projection is the identity
      whatever the disparity; swapping the switch moves no value beyond 4e-8 (float rounding)
  - id: update_mask_not_detached
    file: raft_msf/model/update.py
    original: "mask = self.mask(heads_in.detach() if self.mask_detach else heads_in)"
    replacement: "mask = self.mask(heads_in)"
    tests: [tests/model/test_golden_recurrence.py]
    note: mask_detach ignored (the upsampling loss reaches the GRU through the mask head)

  # ---- predict (raft_msf/inference.py) -----------------------------------------------------
  - id: flip_back_keeps_sf_x
    file: raft_msf/inference.py
    original: "torch.cat([-sf[:, :1], sf[:, 1:]], dim=1)"
    replacement: "torch.cat([sf[:, :1], sf[:, 1:]], dim=1)"
    tests: [tests/model/test_inference.py]
    note: flip_back does not negate the scene flow's x component
  - id: flip_blend_ramp_slope
    file: raft_msf/inference.py
    original: "m_l = 1.0 - torch.clamp(20.0 * (x - 0.05), 0.0, 1.0)"
    replacement: "m_l = 1.0 - torch.clamp(10.0 * (x - 0.05), 0.0, 1.0)"
    tests: [tests/model/test_inference.py]
    note: the blend's ramp twice as long
  - id: flip_blend_masks_swapped
    file: raft_msf/inference.py
    original: "return m_r * l + m_l * r_flipped_back + (1.0 - m_l - m_r) * 0.5 * (l + r_flipped_back)"
    replacement: "return m_l * l + m_r * r_flipped_back + (1.0 - m_l - m_r) * 0.5 * (l + r_flipped_back)"
    tests: [tests/model/test_inference.py]
    note: each edge takes the pass that does not see it
  - id: predict_blend_with_itself
    file: raft_msf/inference.py
    original: "disp = _blend_flipped(out.disp[-1][:b], disp_r)"
    replacement: "disp = _blend_flipped(out.disp[-1][:b], out.disp[-1][:b])"
    tests: [tests/model/test_inference.py]
    note: the disparity is not blended with the flipped pass
  - id: predict_flip_convention_ignored
    file: raft_msf/inference.py
    original: "K_flip = flip_intrinsics(K_net, net_size[1], flip_convention)"
    replacement: "K_flip = flip_intrinsics(K_net, net_size[1])"
    tests: [tests/model/test_inference.py]
    note: flip_convention='release' runs with the pixel convention's principal point
  - id: flip_intrinsics_conventions_swapped
    file: raft_msf/geometry.py
    original: 'mirror = width - 1 if convention == "pixel" else width'
    replacement: 'mirror = width if convention == "pixel" else width - 1'
    tests: [tests/model/test_inference.py]
    note: the two flip conventions' principal points swapped (one pixel apart)
  - id: predict_K_not_scaled_to_network_size
    file: raft_msf/inference.py
    original: "return scale_intrinsics(K, dst[1] / src[1], dst[0] / src[0])"
    replacement: "return K"
    tests: [tests/model/test_inference.py]
    note: the network runs with the intrinsics of the original size
  - id: predict_baseline_not_applied_to_sf
    file: raft_msf/inference.py
    original: "sf = _resize(sf.float(), (height, width)).cpu() * (baseline / model_baseline)"
    replacement: "sf = _resize(sf.float(), (height, width)).cpu()"
    tests: [tests/model/test_inference.py]
    note: a baseline != the model's leaves the scene flow unscaled

  # ---- the release conversion (raft_msf/weights.py) ----------------------------------------
  - id: convert_strips_one_prefix_only
    file: raft_msf/weights.py
    original: '_RELEASE_PREFIXES = ("_model.", "module.")'
    replacement: '_RELEASE_PREFIXES = ("_model.",)'
    tests: [tests/model/test_weights.py]
    note: the DistributedDataParallel prefix module. is kept
  - id: convert_init_head_second_conv_misnamed
    file: raft_msf/weights.py
    original: '(r"^disp_head\.1\.0\.", "disp_init_head.layers.2."),'
    replacement: '(r"^disp_head\.1\.0\.", "disp_init_head.layers.1."),'
    tests: [tests/model/test_weights.py]
    note: the init head's second convolution renamed to the activation's index

  # ---- training checkpoints (raft_msf/train/checkpoint.py) ----------------------------------
  - id: checkpoint_latest_not_atomic
    file: raft_msf/train/checkpoint.py
    original: "    atomic_write_text(directory / LATEST_POINTER, path.name + \"\\n\")\n"
    replacement: "    (directory / LATEST_POINTER).write_text(path.name + \"\\n\")\n"
    tests: [tests/train/test_checkpoint.py]
    note: the latest pointer is rewritten in place (a crash can leave it empty)
  - id: checkpoint_numpy_rng_not_restored
    file: raft_msf/train/checkpoint.py
    original: "    np.random.set_state(_numpy_state_from_plain(state[\"numpy\"]))\n"
    replacement: "    _numpy_state_from_plain(state[\"numpy\"])\n"
    tests: [tests/train/test_checkpoint.py]
    note: the numpy RNG state is decoded but not restored
  - id: checkpoint_prune_removes_latest
    file: raft_msf/train/checkpoint.py
    original: "        if p.name == protected:\n"
    replacement: "        if False:\n"
    tests: [tests/train/test_checkpoint.py]
    note: pruning may delete the checkpoint that latest names
  - id: checkpoint_newer_version_accepted
    file: raft_msf/train/checkpoint.py
    original: "if int(payload.get(\"version\", 0)) > CHECKPOINT_VERSION:"
    replacement: "if int(payload.get(\"version\", 0)) > CHECKPOINT_VERSION + 1:"
    tests: [tests/train/test_checkpoint.py]
    note: a checkpoint of a newer format version is read as if it were this one

  # ---- losses (raft_msf/losses) -------------------------------------------------------------
  - id: ssim_constant_swapped
    file: raft_msf/losses/photometric.py
    original: "numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)"
    replacement: "numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C1)"
    tests: [tests/losses/test_loss_photometric.py]
    note: SSIM's C2 replaced by C1 in the numerator
  - id: photometric_weights_swapped
    file: raft_msf/losses/photometric.py
    original: "return (1 - ssim_weight) * l1 + ssim_weight * ssim"
    replacement: "return ssim_weight * l1 + (1 - ssim_weight) * ssim"
    tests: [tests/losses/test_loss_photometric.py]
    note: alpha weights L1 and SSIM the wrong way round
  - id: smoothness_edge_weight_signed
    file: raft_msf/losses/smoothness.py
    original: "weight_x = torch.exp(-beta * _forward_diff_x(image).abs().mean(dim=1, keepdim=True))"
    replacement: "weight_x = torch.exp(-beta * _forward_diff_x(image).mean(dim=1, keepdim=True).abs())"
    tests: [tests/losses/test_loss_smoothness.py]
    note: the edge weight takes |mean_c dI| instead of mean_c |dI|
  - id: sequence_weights_reversed
    file: raft_msf/losses/selfsup.py
    original: "return [gamma ** (num_iterations - i - 1) for i in range(num_iterations)]"
    replacement: "return [gamma ** i for i in range(num_iterations)]"
    tests: [tests/losses/test_loss_selfsup.py]
    note: the first iteration weighs most
  - id: stereo_reconstruction_wrong_direction
    file: raft_msf/losses/disparity.py
    original: "coords = torch.cat([grid[:, 0:1] - disp_left * shift, grid[:, 1:2]], dim=1)"
    replacement: "coords = torch.cat([grid[:, 0:1] + disp_left * shift, grid[:, 1:2]], dim=1)"
    tests: [tests/losses/test_loss_disparity.py]
    note: the left view is sampled from the right one at u + d
  - id: scene_flow_points_without_sf
    file: raft_msf/losses/scene_flow.py
    original: "point_error = channel_norm(points_src + sf_src - points_warp) / norm_src"
    replacement: "point_error = channel_norm(points_src - points_warp) / norm_src"
    tests: [tests/losses/test_loss_scene_flow.py]
    note: the 3-D point term forgets the scene flow
  - id: scene_flow_consistency_sign
    file: raft_msf/losses/scene_flow.py
    original: "consistency = masked_mean(channel_norm(sf_src + sf_warp) / norm_src, mask_src)"
    replacement: "consistency = masked_mean(channel_norm(sf_src - sf_warp) / norm_src, mask_src)"
    tests: [tests/losses/test_loss_scene_flow.py]
    note: forward-backward consistency asks s_f = s_b instead of s_f = -s_b
  - id: balance_magnitudes_not_detached
    file: raft_msf/losses/selfsup.py
    original: "magnitudes = torch.stack([loss.detach() for loss in losses])"
    replacement: "magnitudes = torch.stack([loss for loss in losses])"
    tests: [tests/losses/test_loss_selfsup.py]
    note: the balancing factors m / L carry gradients

  # ---- KITTI metrics (raft_msf/eval/metrics.py) ---------------------------------------------
  - id: outlier_rule_or
    file: raft_msf/eval/metrics.py
    original: "return (err > abs_thresh) & (rel > rel_thresh)"
    replacement: "return (err > abs_thresh) | (rel > rel_thresh)"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: an outlier by either threshold instead of both
  - id: outlier_rule_not_strict
    file: raft_msf/eval/metrics.py
    original: "return (err > abs_thresh) & (rel > rel_thresh)"
    replacement: "return (err >= abs_thresh) & (rel > rel_thresh)"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: an error of exactly 3 px counts
  - id: flow_outlier_relative_to_prediction
    file: raft_msf/eval/metrics.py
    original: "mag = np.sqrt((gt**2).sum(-1))"
    replacement: "mag = np.sqrt((pred**2).sum(-1))"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: the flow's relative threshold uses the predicted magnitude
  - id: depth_abs_rel_over_prediction
    file: raft_msf/eval/metrics.py
    original: '"abs_rel": float(np.mean(np.abs(gt - pred) / gt)),'
    replacement: '"abs_rel": float(np.mean(np.abs(gt - pred) / pred)),'
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: abs_rel divides by the prediction
  - id: sf_outlier_without_d2
    file: raft_msf/eval/metrics.py
    original: "osf = o1 | o2 | of"
    replacement: "osf = o1 | of"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: SF outliers ignore D2
  - id: sf_valid_without_disp2
    file: raft_msf/eval/metrics.py
    original: "vsf = v1 & v2 & vf"
    replacement: "vsf = v1 & vf"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: SF counted where disp_occ_1 has no GT
  - id: noc_mask_ignored
    file: raft_msf/eval/metrics.py
    original: "n1 = m[\"noc_disp1_valid\"] & v1"
    replacement: "n1 = v1"
    tests: [tests/eval/test_metrics.py, tests/eval/test_evaluator.py]
    note: D1-noc counted over the occ mask
  # ---- the frozen inference snapshot (issue 27) ---------------------------------------------
  - id: snapshot_shares_the_original
    file: raft_msf/model/frozen.py
    original: "    snapshot = copy.deepcopy(model, memo)\n"
    replacement: "    snapshot = model\n"
    tests: [tests/model/test_frozen.py]
    note: the snapshot converts the original's modules in place instead of a copy, and follows later changes
  - id: snapshot_pruning_not_baked_in
    file: raft_msf/model/frozen.py
    original: "                prune.remove(module, hook._tensor_name)\n"
    replacement: "                pass\n"
    tests: [tests/model/test_frozen.py]
    note: a pruned convolution's mask is not made permanent in the snapshot
  - id: snapshot_accepts_training_mode
    file: raft_msf/model/frozen.py
    original: "        if training:\n            raise ValueError(f\"optimize needs a model in eval mode"
    replacement: "        if False:\n            raise ValueError(f\"optimize needs a model in eval mode"
    tests: [tests/model/test_frozen.py]
    note: optimize snapshots a model whose batch norms are in training mode
  - id: snapshot_default_ignores_mixed_precision
    file: raft_msf/model/frozen.py
    original: "    if dtype == torch.float32 or (dtype is None and not model.config.mixed_precision):\n"
    replacement: "    if dtype == torch.float32 or dtype is None:\n"
    tests: [tests/model/test_frozen.py]
    note: a mixed_precision model's default snapshot runs float32
  - id: snapshot_not_frozen_against_moves
    file: raft_msf/model/frozen.py
    original: "        if probe.device != self.device or probe.dtype != torch.float32:\n"
    replacement: "        if False:\n"
    tests: [tests/model/test_frozen.py]
    note: .to(dtype) / .double() on a snapshot silently does nothing instead of refusing
  - id: fold_batch_norm_ignores_running_mean
    file: raft_msf/model/encoder.py
    original: "bias = -norm.running_mean * scale if conv.bias is None else (conv.bias - norm.running_mean) * scale"
    replacement: "bias = 0 * scale if conv.bias is None else conv.bias * scale"
    tests: [tests/model/test_encoder.py, tests/model/test_frozen.py]
    note: the folded convolution drops the batch norm's running mean
  - id: residual_block_adds_into_a_hooked_map
    file: raft_msf/model/encoder.py
    original: "return self.relu(skip + y)"
    replacement: "return self.relu(y.add_(skip))"
    tests: [tests/model/test_encoder.py]
    note: the residual add writes into the second ReLU's output, which a forward hook on the ReLU has kept
  - id: packed_gru_packs_the_wrong_weight
    file: raft_msf/model/update.py
    original: "weight_q=pack_weight(w_q, padding, (b, w_q.shape[1], height, width))"
    replacement: "weight_q=pack_weight(w_zr[:w_q.shape[0]], padding, (b, w_q.shape[1], height, width))"
    tests: [tests/model/test_packed.py]
    note: the snapshot's GRU packs conv_z's share of the stacked weight as conv_q's
  - id: packed_gru_keeps_the_hidden_state_contiguous
    file: raft_msf/model/update.py
    original: "            h = h.contiguous(memory_format=torch.channels_last)\n"
    replacement: ""
    tests: [tests/model/test_packed.py]
    note: the snapshot's GRU runs on a contiguous hidden state (every packed convolution converts its input again)
  - id: keep_freed_memory_leaves_the_trim_threshold
    file: raft_msf/ops/memory.py
    original: "return libc.mallopt(_M_TRIM_THRESHOLD, KEEP_TRIM_THRESHOLD) == 1 and ok"
    replacement: "return ok"
    tests: [tests/ops/test_keep_freed_memory.py]
    note: only the mmap threshold is raised, so glibc still returns the top of the heap (and faults it again)
  - id: cli_does_not_keep_freed_memory
    file: raft_msf/cli.py
    original: "    memory.keep_freed_memory()\n"
    replacement: ""
    tests: [tests/ops/test_keep_freed_memory.py]
    note: the raft-msf commands run with glibc's default thresholds
  - id: packed_motion_encoder_output_contiguous
    file: raft_msf/model/update.py
    original: "            return torch.cat(parts, dim=3).permute(0, 3, 1, 2)\n"
    replacement: "            return torch.cat(parts, dim=3).permute(0, 3, 1, 2).contiguous()\n"
    tests: [tests/model/test_packed.py]
    note: the snapshot's motion features come back contiguous (the GRU converts them again every iteration)
  - id: snapshot_encoders_return_contiguous_maps
    file: raft_msf/model/frozen.py
    original: "    parts = [encoder(image.contiguous(memory_format=torch.channels_last)) for image in x.split(1)]"
    replacement: "    parts = [encoder(image.contiguous(memory_format=torch.channels_last)).contiguous() for image in x.split(1)]"
    tests: [tests/model/test_channels_last.py]
    note: the snapshot's encoders hand back contiguous maps (a copy each, and the GRU converts the context back)

  # ---- the snapshot's fused formulation (issue 29, 2026-12-24) -------------------------------
  - id: fused_encoder_downsample_norm_gets_a_relu
    file: raft_msf/model/fused_encoder.py
    original: "skip = y if downsample is None else self._conv(y, downsample, relu=False)"
    replacement: "skip = y if downsample is None else self._conv(y, downsample, relu=True)"
    tests: [tests/model/test_fused_encoder.py]
    note: the stride-2 blocks' skip (conv1x1 + norm) gets a ReLU RAFT's block does not have
  - id: fused_encoder_residual_without_outer_relu
    file: raft_msf/model/fused_encoder.py
    original: "return torch.ops.aten._add_relu_(y, residual) if relu else y.add_(residual)"
    replacement: "return y.add_(residual)"
    tests: [tests/model/test_fused_encoder.py]
    note: the folded (context) encoder's ReLU(skip + y) loses its ReLU (the downsample skips can be negative)
  - id: packed_post_op_dropped
    file: raft_msf/model/packed.py
    original: "sequential._modules[name] = PackedConv2d(conv, activation, input_size=_input_size(conv, map_size))"
    replacement: "sequential._modules[name] = PackedConv2d(conv, input_size=_input_size(conv, map_size))"
    tests: [tests/model/test_packed.py]
    note: pack_convolutions replaces a Sequential's activation by an Identity without fusing it
  - id: packed_conv_ignores_its_input_size
    file: raft_msf/model/packed.py
    original: "None if self.input_size is None else list(self.input_size))"
    replacement: "None)"
    tests: [tests/model/test_packed.py]
    note: PackedConv2d packs in oneDNN's default blocking whatever input_size says (a reorder per call)
  - id: pack_weight_ignores_its_input_size
    file: raft_msf/model/packed.py
    original: "return _ops()._reorder_convolution_weight(weight, padding, [1, 1], [1, 1], 1, size)"
    replacement: "return _ops()._reorder_convolution_weight(weight, padding, [1, 1], [1, 1], 1)"
    tests: [tests/model/test_packed.py]
    note: pack_weight drops its shape hint
  - id: map_size_height_and_width_swapped
    file: raft_msf/model/packed.py
    original: "(map_size[0], conv.in_channels, map_size[1], map_size[2])"
    replacement: "(map_size[0], conv.in_channels, map_size[2], map_size[1])"
    tests: [tests/model/test_packed.py]
    note: pack_convolutions packs for the transposed map
  - id: motion_conv_not_packed_for_the_grid
    file: raft_msf/model/update.py
    original: "input_size=None if size is None else (size[0], encoder.conv.in_channels, *size[1:]))"
    replacement: "input_size=None)"
    tests: [tests/model/test_frozen.py]
    note: the motion encoder's padded output convolution ignores the snapshot's grid
  - id: gru_packed_without_the_context_shape
    file: raft_msf/model/update.py
    original: "passes = passes._replace(weight_zr=pack_weight(w_zr, padding, (b, w_zr.shape[1], height, width)),"
    replacement: "passes = passes._replace(weight_zr=pack_weight(w_zr, padding),"
    tests: [tests/model/test_packed.py]
    note: the GRU's stacked z/r weight is packed in oneDNN's default blocking
  - id: snapshot_grid_not_passed_to_the_stages
    file: raft_msf/model/frozen.py
    original: "stage = _float32_stage(stage, grid)"
    replacement: "stage = _float32_stage(stage, None)"
    tests: [tests/model/test_frozen.py]
    note: optimize(image_size=) packs nothing for the size
  - id: snapshot_grid_batch_ignored
    file: raft_msf/model/frozen.py
    original: "return batch_size, size[0] // DOWNSAMPLE, size[1] // DOWNSAMPLE"
    replacement: "return 1, size[0] // DOWNSAMPLE, size[1] // DOWNSAMPLE"
    tests: [tests/model/test_frozen.py]
    note: the snapshot packs for batch 1 whatever batch_size says
  - id: predict_snapshot_not_sized
    file: raft_msf/inference.py
    original: "net = as_inference_model(model, net_size, 2 * b if flip_postprocess else b)"
    replacement: "net = as_inference_model(model)"
    tests: [tests/model/test_frozen.py]
    note: predict's snapshot is packed for no size
  - id: fused_encoder_packs_without_the_input_shape
    file: raft_msf/model/fused_encoder.py
    original: "weight.contiguous(), conv.padding, conv.stride, [1, 1], 1, [1, weight.shape[1], *hw])"
    replacement: "weight.contiguous(), conv.padding, conv.stride, [1, 1], 1)"
    tests: [tests/model/test_fused_encoder.py]
    note: the encoder's weights are packed in oneDNN's default blocking, not its convolution's
  - id: fused_encoder_ignores_the_stride_in_the_map_size
    file: raft_msf/model/fused_encoder.py
    original: "return ((hw[0] + 2 * conv.padding[0] - kh) // conv.stride[0] + 1,"
    replacement: "return ((hw[0] + 2 * conv.padding[0] - kh) + 1,"
    tests: [tests/model/test_fused_encoder.py]
    note: the packing hints of the layers after a strided convolution have the wrong height
  - id: fused_encoder_forward_takes_the_dense_weight
    file: raft_msf/model/fused_encoder.py
    original: "weight = self._packed.get(conv.weight, self._buffers[conv.weight])"
    replacement: "weight = self._buffers[conv.weight]"
    tests: [tests/model/test_fused_encoder.py]
    note: the packed weights are made and never used
  - id: snapshot_encoders_not_packed_for_the_size
    file: raft_msf/model/frozen.py
    original: "return FusedEncoder(folded, None if grid is None else (grid[1] * DOWNSAMPLE, grid[2] * DOWNSAMPLE))"
    replacement: "return FusedEncoder(folded)"
    tests: [tests/model/test_frozen.py]
    note: optimize(image_size=) leaves the encoders' weights dense
  - id: infer_snapshot_ignores_the_flipped_batch
    file: raft_msf/cli.py
    original: "model = _compiled_if(model, args.compile, tuple(args.size), 2 if args.flip_pp else 1)"
    replacement: "model = _compiled_if(model, args.compile, tuple(args.size), 1)"
    tests: [tests/test_cli.py]
    note: raft-msf infer --flip-pp packs its snapshot for one image per call instead of the pair and its flip
  - id: kitti_eval_snapshot_not_sized
    file: raft_msf/eval/evaluator.py
    original: "net = as_inference_model(model, size, 2 if bidirectional else 1)"
    replacement: "net = as_inference_model(model)"
    tests: [tests/eval/test_evaluator.py]
    note: the KITTI evaluation's snapshot is packed for no size
  - id: packed_gru_context_terms_swapped
    file: raft_msf/model/update.py
    original: "p[\"context_q\"](context)) for p in self.passes))"
    replacement: "p[\"context_q\"](context)) for p in self.passes[::-1]))"
    tests: [tests/model/test_packed.py]
    note: the sized GRU prepares its 5x1 pass for the 1x5 one and back
  - id: packed_gru_zr_bias_dropped
    file: raft_msf/model/update.py
    original: "\"context_zr\": (c_zr, torch.cat([convz.bias, convr.bias])),"
    replacement: "\"context_zr\": (c_zr, torch.zeros_like(torch.cat([convz.bias, convr.bias]))),"
    tests: [tests/model/test_packed.py]
    note: the sized GRU's z/r gates lose their biases
  - id: packed_gru_passes_stale_after_load
    file: raft_msf/model/update.py
    original: "    gru._pack_passes()\n"
    replacement: "    pass\n"
    tests: [tests/model/test_packed.py]
    note: load_state_dict updates the sized GRU's convolutions but not the passes derived from them
  - id: sized_update_block_keeps_the_per_image_gru
    file: raft_msf/model/update.py
    original: "        packed.gru = PackedSepConvGRU(gru, size)\n"
    replacement: "        pass\n"
    tests: [tests/model/test_packed.py, tests/model/test_frozen.py]
    note: a sized snapshot's GRU splits and packs its weights for every image again
  - id: motion_states_written_in_the_wrong_order
    file: raft_msf/model/update.py
    original: "motion[:, -STATE_CHANNELS:] = torch.cat([flow, disp, sf], dim=1)"
    replacement: "motion[:, -STATE_CHANNELS:] = torch.cat([flow, sf, disp], dim=1)"
    tests: [tests/model/test_packed.py, tests/model/test_frozen.py]
    note: the snapshot's motion encoder writes the raw states into its padding in another order than the concatenation
  - id: instance_norm_wrapper_drops_relu
    file: raft_msf/ops/normalization.py
    original: "_ops.instance_norm_(x, residual, float(eps), bool(relu))"
    replacement: "_ops.instance_norm_(x, residual, float(eps), False)"
    tests: [tests/ops/test_instance_norm.py]
    note: instance_norm_ on the CPU ignores relu=True
  - id: instance_norm_reference_drops_the_last_relu
    file: raft_msf/ops/reference.py
    original: "    return torch.relu(y) if relu else y\n"
    replacement: "    return y\n"
    tests: [tests/ops/test_instance_norm.py]
    note: the reference's ReLU(skip + y) loses its ReLU
  - id: corr_lookup_reference_ignores_channels_last
    file: raft_msf/ops/correlation.py
    original: "        return out.contiguous(memory_format=torch.channels_last) if channels_last else out\n    return _ops.corr_lookup("
    replacement: "        return out\n    return _ops.corr_lookup("
    tests: [tests/ops/test_corr_lookup.py]
    note: corr_lookup's reference path returns a contiguous map when channels-last was asked for
  - id: snapshot_gru_update_takes_the_reset_gate
    file: raft_msf/model/update.py
    original: "return gru_update_(self._conv(x, p.weight_q, padding, p.context_q), h, zr[:, :self.hidden_dim])"
    replacement: "return gru_update_(self._conv(x, p.weight_q, padding, p.context_q), h, zr[:, self.hidden_dim:])"
    tests: [tests/model/test_packed.py, tests/model/test_frozen.py]
    note: the snapshot's GRU updates its state with r instead of z
  - id: gru_gates_reference_gates_the_motion
    file: raft_msf/ops/reference.py
    original: "return gates, torch.cat([x[:, :hidden] * gates[:, hidden:], x[:, hidden:]], dim=1)"
    replacement: "return gates, x * torch.cat([gates[:, hidden:], gates[:, :x.shape[1] - hidden]], dim=1)"
    tests: [tests/ops/test_gru_gates.py]
    note: the reference multiplies the motion channels too
  # ---- benchmarks: the floor's split and issue 29's targets (session 35) --------------------
  - id: conv_in_call_calls_not_per_call
    file: benchmarks/compute_floor.py
    original: "n = len(timer.seconds[sig]) / calls"
    replacement: "n = len(timer.seconds[sig])"
    tests: [tests/ops/test_benchmark_floors.py]
    note: conv_in_call counts every timed run's convolutions as one call's
  - id: conv_in_call_rest_is_the_wall
    file: benchmarks/compute_floor.py
    original: '"rest_s": wall - in_call_s,'
    replacement: '"rest_s": wall,'
    tests: [tests/ops/test_benchmark_floors.py]
    note: the rest of the call keeps the convolutions' time
  - id: conv_in_call_misses_in_place_convolutions
    file: benchmarks/compute_floor.py
    original: 'if func._schema.name.rstrip("_") not in CONV_OP_NAMES:'
    replacement: "if func._schema.name not in CONV_OP_NAMES:"
    tests: [tests/ops/test_benchmark_floors.py]
    note: an in-place convolution passes untimed (missing from the convolutions' total) instead of being refused
  - id: above_floor_cache_term_not_a_difference
    file: benchmarks/model_runtime.py
    original: '"conv_cache_s": convs["in_call_s"] - convs["alone_s"],'
    replacement: '"conv_cache_s": convs["in_call_s"],'
    tests: [tests/ops/test_benchmark_floors.py]
    note: the cache-state term counts the convolutions' whole time
  - id: target_share_strict
    file: benchmarks/model_runtime.py
    original: '"value": share, "met": share >= TARGET_SHARE_OF_PEAK_FLOOR,'
    replacement: '"value": share, "met": share > TARGET_SHARE_OF_PEAK_FLOOR,'
    tests: [tests/ops/test_benchmark_floors.py]
    note: a share exactly at the 90 % line reads as not met
  - id: targets_at_every_size
    file: benchmarks/model_runtime.py
    original: 'if tuple(r["size"]) not in TARGET_SIZES:'
    replacement: "if False:"
    tests: [tests/ops/test_benchmark_floors.py]
    note: the targets are judged at sizes the issue does not set them for (the quick size)
