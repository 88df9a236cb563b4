// Argument checks shared by the CPU kernels. Each failure raises a RuntimeError (through
// TORCH_CHECK) whose text names the argument, states what was expected and prints what came.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <string>
#include <vector>

namespace raft_msf {

// Shape as "(2, 3, 4)" for messages.
inline std::string shape_str(const at::Tensor& t) {
  std::string s = "(";
  for (int64_t i = 0; i < t.dim(); ++i) {
    if (i) s += ", ";
    s += std::to_string(t.size(i));
  }
  return s + ")";
}

}  // namespace raft_msf

// `t` must have `ndim` dimensions; `layout` describes them, e.g. "(B, C, H, W)".
#define RAFT_MSF_CHECK_DIM(t, ndim, name, layout)                                              \
  TORCH_CHECK((t).dim() == (ndim), name " must be a ", ndim, "-D ", layout, " tensor, got ", \
              (t).dim(), "-D with shape ", ::raft_msf::shape_str(t))

// `t` must be float32 or float64 (the dtypes every kernel dispatches).
#define RAFT_MSF_CHECK_FLOATING(t, name)                                                        \
  TORCH_CHECK((t).scalar_type() == at::kFloat || (t).scalar_type() == at::kDouble,            \
              name " must be float32 or float64, got ", (t).scalar_type())

// `a` and `b` must share dtype.
#define RAFT_MSF_CHECK_SAME_DTYPE(a, b, name_a, name_b)                                        \
  TORCH_CHECK((a).scalar_type() == (b).scalar_type(), name_a " and " name_b                   \
              " must have the same dtype, got ", (a).scalar_type(), " and ", (b).scalar_type())

// `t` must live on the CPU (CPU kernels only; other devices take the Python reference).
#define RAFT_MSF_CHECK_CPU(t, name) \
  TORCH_CHECK((t).device().is_cpu(), name " must be a CPU tensor, got device ", (t).device())

// Size `dim` of `t` must equal `expected`.
#define RAFT_MSF_CHECK_SIZE(t, dim, expected, name, what)                                      \
  TORCH_CHECK((t).size(dim) == (expected), name " must have ", what, " = ", (expected),       \
              ", got ", (t).size(dim), " (shape ", ::raft_msf::shape_str(t), ")")
