cmake_minimum_required(VERSION 3.18...3.31)
project(raft_msf LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)

# Build against the torch that this interpreter imports (never a second copy found on
# CMAKE_PREFIX_PATH), and record its version so the loader can refuse a mismatch.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import torch; print(torch.utils.cmake_prefix_path); print(torch.__version__); print(int(torch.compiled_with_cxx11_abi()))"
  OUTPUT_VARIABLE TORCH_INFO OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
string(REPLACE "\n" ";" TORCH_INFO "${TORCH_INFO}")
list(GET TORCH_INFO 0 TORCH_CMAKE_PREFIX)
list(GET TORCH_INFO 1 TORCH_VERSION_STRING)
list(GET TORCH_INFO 2 TORCH_CXX11_ABI)
set(Torch_DIR "${TORCH_CMAKE_PREFIX}/Torch")
find_package(Torch REQUIRED CONFIG)
# Without -fopenmp at::parallel_for silently runs serially.
find_package(OpenMP REQUIRED)

file(GLOB RAFT_MSF_SOURCES CONFIGURE_DEPENDS
     "${CMAKE_CURRENT_SOURCE_DIR}/csrc/*.cpp"
     "${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/*.cpp"
     "${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/cpu/*.cpp")

Python_add_library(_C MODULE WITH_SOABI ${RAFT_MSF_SOURCES})
target_include_directories(_C PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/csrc")
target_link_libraries(_C PRIVATE torch_cpu c10 OpenMP::OpenMP_CXX)
target_compile_definitions(_C PRIVATE _GLIBCXX_USE_CXX11_ABI=${TORCH_CXX11_ABI})
set_target_properties(_C PROPERTIES CXX_VISIBILITY_PRESET hidden
                      INSTALL_RPATH "$ORIGIN/../torch/lib")

# ---- Run-time ISA dispatch (csrc/ops/cpu/isa/cpu_capability.h) ------------------------------
# Every kernel TU in csrc/ops/cpu/isa/*_isa.cpp is compiled once per capability, with that
# capability's flags and RAFT_MSF_ISA_NS naming its namespace; the library picks one copy at
# load from the CPU's features. Non-x86 (or non-GCC/Clang) builds hold the baseline copy only.
file(GLOB RAFT_MSF_ISA_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/cpu/isa/*_isa.cpp")
target_sources(_C PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/cpu/isa/cpu_capability.cpp")
set(RAFT_MSF_ISA_LIST baseline)
set(RAFT_MSF_ISA_FLAGS_baseline "")
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$" AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  list(APPEND RAFT_MSF_ISA_LIST avx2 avx512)
  set(RAFT_MSF_ISA_FLAGS_avx2 -mavx2 -mfma)
  set(RAFT_MSF_ISA_FLAGS_avx512 -mavx512f -mavx512vl -mavx512bw -mavx512dq -mavx2 -mfma)
  target_compile_definitions(_C PRIVATE RAFT_MSF_X86_ISA_KERNELS=1)
endif()
foreach(isa IN LISTS RAFT_MSF_ISA_LIST)
  add_library(raft_msf_isa_${isa} OBJECT ${RAFT_MSF_ISA_SOURCES})
  target_include_directories(raft_msf_isa_${isa} PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/csrc")
  target_compile_definitions(raft_msf_isa_${isa} PRIVATE RAFT_MSF_ISA_NS=${isa})
  target_compile_options(raft_msf_isa_${isa} PRIVATE ${RAFT_MSF_ISA_FLAGS_${isa}})
  set_target_properties(raft_msf_isa_${isa} PROPERTIES POSITION_INDEPENDENT_CODE ON CXX_VISIBILITY_PRESET hidden)
  target_sources(_C PRIVATE $<TARGET_OBJECTS:raft_msf_isa_${isa}>)
endforeach()

option(RAFT_MSF_NATIVE "Compile with -march=native (local benchmarks only; not portable)" OFF)
if(RAFT_MSF_NATIVE)
  target_compile_options(_C PRIVATE -march=native)
endif()

option(RAFT_MSF_SANITIZE "Build with AddressSanitizer (for the tests only; see README, Tests)" OFF)
if(RAFT_MSF_SANITIZE)
  target_compile_options(_C PRIVATE -fsanitize=address -fno-omit-frame-pointer -g)
  target_link_options(_C PRIVATE -fsanitize=address)
endif()

file(WRITE "${CMAKE_CURRENT_BINARY_DIR}/_C_torch_version.txt" "${TORCH_VERSION_STRING}\n")
install(TARGETS _C LIBRARY DESTINATION raft_msf)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/_C_torch_version.txt" DESTINATION raft_msf)
