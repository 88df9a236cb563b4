// Schemas of the SepConvGRU's gate ops (inference, in place): the elementwise steps between its
// convolutions, one pass each (raft_msf/model/update.py, SepConvGRU).
//
// gru_gates_(zr, x, hidden) -> ()
//   Args:
//     zr (B, 2 * hidden, H, W): the z and r pre-activations (z first), dense channels-last.
//     x  (B, C, H, W), C >= hidden: the GRU's [h, motion] input, dense channels-last, same dtype.
//   Result (in place): zr = sigmoid(zr); x[:, :hidden] = x[:, :hidden] * r with r = zr[:, hidden:].
//
// gru_update_(q, h, z) -> ()
//   Args:
//     q (B, hidden, H, W): the candidate's pre-activation, dense channels-last; overwritten.
//     h (B, hidden, H, W): the state; z (B, hidden, H, W): the update gate. Both with the channels
//       of a pixel contiguous (channels-last, or a channel slice of such a map: zr[:, :hidden]).
//   Result (in place): q = h + z * (tanh(q) - h), i.e. (1 - z) h + z tanh(q).
//
//   float32 runs the vectorised copy of the active ISA (sigmoid as 1 / (1 + e^-x) with vec.h's
//   vexp, tanh as 2 sigmoid(2x) - 1: within 3e-7 of torch), float64 scalar loops (std::exp). Every
//   element depends on its own inputs only: the same bits on any thread count. NaN stays NaN.
//   Inference only: an autograd kernel refuses tensors that require grad (grad mode on).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("gru_gates_(Tensor(a!) zr, Tensor(b!) x, int hidden) -> ()");
  m.def("gru_update_(Tensor(a!) q, Tensor h, Tensor z) -> ()");
}
