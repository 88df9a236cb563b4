// Schema of instance_norm_ (instance normalisation with its activation and residual add, in place).
//
// instance_norm_(x, residual=None, eps=1e-5, relu=False) -> ()
//   Args:
//     x        (B, C, H, W): float32 or float64, channels-last and dense (a convolution's
//              output in oneDNN's layout); overwritten with the result.
//     residual (B, C, H, W) or None: same dtype, any layout (read only).
//     eps > 0 (finite); relu: apply ReLU (see below).
//   Result, written into x, per image b and channel c over its H * W pixels:
//     n = (x - mean) / sqrt(var + eps)   mean and biased variance of x[b, c] (torch.instance_norm,
//                                        no affine parameters, no running statistics)
//     a = relu ? max(n, 0) : n
//     x = residual is None ? a : (relu ? max(a + residual, 0) : a + residual)
//   i.e. the normalisation, ReLU and "ReLU(skip + y)" of RAFT's residual block in one op.
//   A NaN or an infinity in x[b, c] makes x[b, c] NaN (ReLU keeps NaN, as torch.relu). Empty
//   tensors are left alone. A single pixel normalises to 0.
//   The statistics are summed about a shift (the channel's first pixel) in float32 per chunk of
//   kStatsChunk pixels, then over the chunks in order in float64; the result is the same on any
//   thread count and, for float32, the same on the AVX2 and AVX-512 copies (the lanes hold
//   channels, never pixels; the baseline copy, without fused multiply-add, differs by rounding).
//   x - mean is computed as (x - shift) - (mean - shift), so a mean far from zero against the
//   spread costs no accuracy (float32 squares overflow for |x - shift| beyond ~1e19).
//   Inference only: no autograd formula (raft_msf/ops/normalization.py refuses tensors that
//   require grad while grad mode is on).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("instance_norm_(Tensor(a!) x, Tensor? residual=None, float eps=1e-5, bool relu=False) -> ()");
}
