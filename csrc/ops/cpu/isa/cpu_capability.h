// Run-time ISA dispatch of the vectorised kernels (ATen's CPU_CAPABILITY scheme, in small).
//
// Each kernel translation unit under csrc/ops/cpu/isa/ is compiled once per capability with
// that capability's flags (CMakeLists.txt) and its entry points land in the namespace named
// after it (raft_msf::isa::baseline, ::avx2, ::avx512). The process-wide active capability is
// chosen once at load as the best one the CPU (and OS) supports; raft_msf/ops/_isa.py lets
// RAFT_MSF_ISA or the tests force another supported one through _set_cpu_capability.
#pragma once

#include <string>
#include <vector>

namespace raft_msf {
namespace isa {

enum class Capability : int { baseline = 0, avx2 = 1, avx512 = 2 };

// "baseline", "avx2", "avx512".
const char* capability_name(Capability c);

// Capabilities this build holds kernels for and this host can run, best last.
std::vector<Capability> supported_capabilities();

// The capability the kernels dispatch on now.
Capability active_capability();

// Switch the dispatch (by name); throws if the name is unknown or the capability unsupported.
void set_active_capability(const std::string& name);

}  // namespace isa
}  // namespace raft_msf
