// The Autograd-key kernels of the in-place inference ops (instance_norm_, gru_gates_, gru_update_):
// they have no gradient formula, so with grad mode on a tensor that requires grad is refused
// (without such a kernel autograd would pass the op by and give wrong gradients silently);
// otherwise the call goes on below autograd and the mutated tensors' versions are bumped, as for
// any in-place op.
#pragma once

#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <c10/util/Exception.h>

#include <initializer_list>

namespace raft_msf {

// Throws when grad mode is on and one of `tensors` requires grad; `op` names the op.
inline void refuse_grad(std::initializer_list<const at::Tensor*> tensors, const char* op) {
  if (!at::GradMode::is_enabled()) return;
  for (const at::Tensor* t : tensors)
    TORCH_CHECK(!t->requires_grad(), op, " is inference-only (no gradient): call it under torch.no_grad()");
}

// Runs `call` below the autograd and in-place/view keys, then bumps the versions of `mutated`.
template <typename Call>
void call_in_place_below_autograd(std::initializer_list<const at::Tensor*> mutated, const Call& call) {
  {
    at::AutoDispatchBelowADInplaceOrView guard;
    call();
  }
  for (const at::Tensor* t : mutated) t->unsafeGetTensorImpl()->bump_version();
}

}  // namespace raft_msf
