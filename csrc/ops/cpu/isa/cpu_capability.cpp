// The active ISA capability (cpu_capability.h) and the ops that expose it to Python:
//   _cpu_capability() -> str               the capability the kernels dispatch on now
//   _cpu_capabilities() -> str[]           those this build and host support, best last
//   _set_cpu_capability(str name) -> ()    switch (error if unknown or unsupported here)
// The default is the best supported capability, detected once when the library loads.
#include "ops/cpu/isa/cpu_capability.h"

#include <c10/util/Exception.h>
#include <torch/library.h>

#include <atomic>

namespace raft_msf {
namespace isa {
namespace {

bool host_supports(Capability c) {
  switch (c) {
    case Capability::baseline:
      return true;
#if defined(RAFT_MSF_X86_ISA_KERNELS)
    case Capability::avx2:
      return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    case Capability::avx512:
      return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
             __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq") &&
             __builtin_cpu_supports("fma");
#endif
    default:
      return false;
  }
}

constexpr Capability kAll[] = {Capability::baseline, Capability::avx2, Capability::avx512};

Capability detect_best() {
  Capability best = Capability::baseline;
  for (Capability c : kAll)
    if (host_supports(c)) best = c;
  return best;
}

std::atomic<int>& active_slot() {
  static std::atomic<int> slot{static_cast<int>(detect_best())};
  return slot;
}

std::string cpu_capability_op() { return capability_name(active_capability()); }

std::vector<std::string> cpu_capabilities_op() {
  std::vector<std::string> names;
  for (Capability c : supported_capabilities()) names.emplace_back(capability_name(c));
  return names;
}

void set_cpu_capability_op(const std::string& name) { set_active_capability(name); }

}  // namespace

const char* capability_name(Capability c) {
  switch (c) {
    case Capability::baseline:
      return "baseline";
    case Capability::avx2:
      return "avx2";
    case Capability::avx512:
      return "avx512";
  }
  return "unknown";
}

std::vector<Capability> supported_capabilities() {
  std::vector<Capability> out;
  for (Capability c : kAll)
    if (host_supports(c)) out.push_back(c);
  return out;
}

Capability active_capability() { return static_cast<Capability>(active_slot().load(std::memory_order_relaxed)); }

void set_active_capability(const std::string& name) {
  for (Capability c : kAll) {
    if (name != capability_name(c)) continue;
    TORCH_CHECK(host_supports(c), "CPU capability '", name, "' is not supported by this ",
                c == Capability::baseline ? "build" : "CPU or build", "; supported: ", c10::Join(", ", cpu_capabilities_op()));
    active_slot().store(static_cast<int>(c), std::memory_order_relaxed);
    return;
  }
  TORCH_CHECK(false, "unknown CPU capability '", name, "'; expected one of baseline, avx2, avx512");
}

}  // namespace isa

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("_cpu_capability() -> str");
  m.def("_cpu_capabilities() -> str[]");
  m.def("_set_cpu_capability(str name) -> ()");
}

TORCH_LIBRARY_IMPL(raft_msf, CompositeExplicitAutograd, m) {
  m.impl("_cpu_capability", &isa::cpu_capability_op);
  m.impl("_cpu_capabilities", &isa::cpu_capabilities_op);
  m.impl("_set_cpu_capability", &isa::set_cpu_capability_op);
}

}  // namespace raft_msf
