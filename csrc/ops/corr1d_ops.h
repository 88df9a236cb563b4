// Contracts of the 1-D (stereo, RAFT-Stereo) correlation ops (schemas in corr1d_pyramid.cpp,
// corr1d_lookup.cpp, corr1d_lookup_alt.cpp; CPU kernels in cpu/corr1d_*_kernel.cpp; Python API,
// fake kernels and autograd in raft_msf/ops/correlation1d.py; written semantics in
// raft_msf/ops/reference.py). The 2-D ops are in corr_ops.h; conventions are the same.
//
// Conventions: float32 or float64 CPU tensors (accumulation in at::opmath_type), any strides
// (the kernels make inputs contiguous). A source pixel (b, h, w1) only correlates with the
// target pixels (b, h, :) of the same row (rectified stereo). coords are x (column) positions
// in pixels of the level-0 target row, pixel centres at integers (align_corners=True); a coords
// tensor may have 1 channel (x) or 2 (x, y): y is ignored (RAFT-Stereo reads coords[:, :1]) and
// gets a zero gradient. K = 2r + 1. Query rows n = (b*H + h)*W1 + w1.
//
// corr1d_pyramid(fmap1, fmap2, num_levels, scale) -> Tensor[]
//   Args:
//     fmap1 (B, C, H, W1), fmap2 (B, C, H, W2): feature maps, same B, C, H and dtype.
//     num_levels L >= 1, with W2 >> (L-1) >= 1.
//     scale: factor of the dot products (RAFT-Stereo: 1/sqrt(C)).
//   Returns:
//     L contiguous tensors, level l of shape (B*H*W1, W2 >> l):
//     level 0 [n, j] = scale * <fmap1[b, :, h, w1], fmap2[b, :, h, j]>,
//     level l = average pool by 2 (floor) of level l-1 (RAFT-Stereo's avg_pool2d([1, 2])).
//
// _corr1d_pyramid_backward(grads, fmap1?, fmap2?, fmap1_size, fmap2_size, scale) -> (Tensor, Tensor)
//   grads: L optional tensors shaped like the levels. Returns (grad_fmap1, grad_fmap2) of
//   fmap1_size / fmap2_size; grad_fmap1 needs fmap2, grad_fmap2 needs fmap1; a missing input
//   gives zeros for the gradient that needs it. Per image row (b, h): the level gradients are
//   un-pooled into one (W1, W2) tile, then two GEMMs with the row's features; no
//   volume-sized gradient is formed. Rows are owned by one thread: deterministic.
//
// corr1d_lookup(pyramid, coords, radius) -> Tensor
//   Args:
//     pyramid: L >= 1 tensors (B*H*W1, w_l), w_l >= 1, same dtype as coords.
//     coords (B, 1 or 2, H, W1): lookup centres, x in level-0 pixels; level l uses x / 2^l.
//     radius r >= 0.
//   Returns:
//     (B, L*K, H, W1); channel l*K + a = level l linearly interpolated at x/2^l + a - r,
//     zero outside the row; NaN/Inf centres give zeros.
//
// _corr1d_lookup_backward(grad, pyramid, coords, radius, need_pyramid, need_coords) -> (Tensor[], Tensor)
//   Returns (level gradients, coords gradient). Level gradients are dense tensors shaped like
//   the levels (an empty list when need_pyramid is false), nonzero only on the K+1 lattice
//   points of each query; each row is written by one thread. The coords gradient (shape of
//   coords, zeros when need_coords is false, channel 1 always zero) is that of the weights.
//
// _corr1d_block_backward(grads, coords, fmap1, fmap2, num_levels, radius, scale, need_fmap1,
//                        need_fmap2) -> (Tensor, Tensor)
//   CorrBlock1D's deferred backward: (grad_fmap1, grad_fmap2) of sum_t <grads[t],
//   corr1d_lookup(corr1d_pyramid(fmap1, fmap2, num_levels, scale), coords[t], radius)>, T >= 0
//   lookups, grads[t] (B, L*K, H, W1) of any strides (expanded ones too). Per image row (b, h):
//   the lookups' lattice gradients, in list order, are un-pooled into one (W1, W2) tile, then
//   two GEMMs; no volume-sized buffer. Zeros for a gradient not asked for. Deterministic.
//
// corr1d_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale) -> Tensor
//   Same output as corr1d_lookup(corr1d_pyramid(fmap1, fmap2, num_levels, scale), coords, radius)
//   with B, H, W1 from fmap1, without storing the volume: each thread builds the levels of one
//   image row at a time (a (W1, W2) GEMM tile and its pools), looks that row's queries up and
//   drops the tile. Extra memory O(threads * W1 * W2) instead of O(B*H*W1*W2).
//
// _corr1d_lookup_alt_backward(grad, fmap1, fmap2, coords, num_levels, radius, scale, need_fmap1,
//                             need_fmap2, need_coords) -> (Tensor, Tensor, Tensor)
//   (grad_fmap1, grad_fmap2, grad_coords); zeros for a gradient not asked for. The feature
//   gradients are _corr1d_block_backward's with this one lookup; the coords gradient rebuilds
//   the row tiles. Split by image rows, every output element has one writer: no buffers or
//   atomics, the same bits for any thread count.
#pragma once
