// Contracts of the correlation ops (schemas in corr_pyramid.cpp, corr_lookup.cpp,
// corr_lookup_alt.cpp; CPU kernels in cpu/corr_*_kernel.cpp; Python API, fake kernels and
// autograd in raft_msf/ops/correlation.py; written semantics in raft_msf/ops/reference.py).
//
// Conventions: float32 or float64 CPU tensors (accumulation in at::opmath_type), any strides
// (the kernels make inputs contiguous). coords are in pixels of the level-0 target grid,
// x (column) first; pixel centres at integer coordinates (align_corners=True). K = 2r + 1.
//
// corr_pyramid(fmap1, fmap2, num_levels, scale) -> Tensor[]
//   Args:
//     fmap1 (B, C, H1, W1), fmap2 (B, C, H2, W2): feature maps, same B, C and dtype.
//     num_levels L >= 1, with H2 >> (L-1) >= 1 and W2 >> (L-1) >= 1.
//     scale: factor of the dot products (RAFT: 1/sqrt(C)).
//   Returns:
//     L contiguous tensors, level l of shape (B*H1*W1, H2 >> l, W2 >> l):
//     level 0 = scale * <fmap1[b, :, i], fmap2[b, :, j]> (i row-major source pixel),
//     level l = 2x2 average pool (floor) of level l-1 over the target dims.
//
// _corr_pyramid_backward(grads, fmap1?, fmap2?, fmap1_size, fmap2_size, scale) -> (Tensor, Tensor)
//   grads: L optional tensors shaped like the levels. Returns (grad_fmap1, grad_fmap2) of
//   fmap1_size / fmap2_size; grad_fmap1 needs fmap2, grad_fmap2 needs fmap1; a missing
//   input gives zeros for the gradient that needs it. Computed per level by linearity
//   (level l = scale * fmap1^T pool_l(fmap2)), so no level-0-sized gradient is formed.
//
// corr_lookup(pyramid, coords, radius, channels_last=False) -> Tensor
//   Args:
//     pyramid: L >= 1 tensors (B*H1*W1, h_l, w_l), h_l, w_l >= 1, same dtype as coords.
//     coords (B, 2, H1, W1): lookup centres in level-0 pixels; level l uses coords / 2^l.
//     radius r >= 0.
//     channels_last: the output in channels-last memory (each query's L*K*K values
//       contiguous, what a channels-last convolution reads) instead of contiguous; the same
//       values, bit for bit.
//   Returns:
//     (B, L*K*K, H1, W1); channel l*K*K + a*K + b = level l bilinearly sampled at
//     (x/2^l + a - r, y/2^l + b - r), zero outside the map; NaN/Inf centres give zeros.
//
// _corr_lookup_backward(grad, pyramid, coords, radius, need_pyramid, need_coords) -> (Tensor[], Tensor)
//   Returns (level gradients, coords gradient). Level gradients are dense tensors shaped
//   like the levels (an empty list when need_pyramid is false), nonzero only inside the
//   (K+1)^2 lattice of each query row; each row is written by one thread. The coords
//   gradient (zeros when need_coords is false) is that of the bilinear weights.
//
// _corr_lookup_fused(pyramid, fmap1_cl, fmap2_cl, coords, radius) -> Tensor
//   The CorrBlock lookup: the output of corr_lookup(pyramid, coords, radius), where the
//   pyramid equals the correlation of fmap1_cl (B, H1*W1, C), the pre-scaled channels-last
//   fmap1, with fmap2_cl[l] (B, h_l, w_l, C), the channels-last fmap2 pooled l times. Its
//   autograd goes to fmap1_cl and fmap2_cl (not to the pyramid) through
//
// _corr_lookup_fused_backward(grad, fmap1_cl, fmap2_cl, coords, radius, need_fmap1, need_fmap2,
//                             need_coords) -> (Tensor, Tensor[], Tensor)
//   (d fmap1_cl, d fmap2_cl (empty list unless need_fmap2), d coords): the volume-free
//   backward, work only inside the (K+1)^2 windows, no volume-sized gradient.
//
// _corr_block_backward(grads, coords, fmap1, fmap2, num_levels, radius, scale, need_fmap1,
//                      need_fmap2) -> (Tensor, Tensor)
//   CorrBlock's deferred backward: (grad_fmap1, grad_fmap2) of sum_t <grads[t],
//   corr_lookup(corr_pyramid(fmap1, fmap2, num_levels, scale), coords[t], radius)>, T >= 0
//   lookups, grads[t] (B, L*K*K, H1, W1) of any strides (expanded ones too). One pass over
//   the query rows: per row and level the lookups' lattice gradients are summed in list order
//   into a tile over the bounding box of the row's windows, then GEMV / rank-1 updates with
//   the channels-last features; fmap2's side in one buffer per chunk (chunks by problem size,
//   never by thread count), reduced in chunk order. Zeros for a gradient not asked for.
//
// corr_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale) -> Tensor
//   Same output as corr_lookup(corr_pyramid(fmap1, fmap2, num_levels, scale), coords, radius)
//   with H1, W1 from fmap1, computed on the fly against average-pooled fmap2 levels
//   ((K+1)^2 dot products per level and query); memory O(B*C*H*W).
//
// _corr_lookup_alt_backward(grad, fmap1?, fmap2?, coords, fmap1_size, fmap2_size, num_levels,
//                           radius, scale, need_fmap1, need_fmap2, need_coords) -> (Tensor, Tensor, Tensor)
//   (grad_fmap1, grad_fmap2, grad_coords); zeros for a gradient not asked for. Needs fmap2
//   for grad_fmap1, fmap1 for grad_fmap2 and both for grad_coords. grad_fmap1 is written
//   per query pixel (owner computes); grad_fmap2 is accumulated into one buffer per
//   chunk (chunks by problem size, never by thread count) reduced in a fixed order: the same
//   bits on any thread count, no atomics.
#pragma once
