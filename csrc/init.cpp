// The `_C` extension module. Importing it loads this shared library, whose static
// initialisers run every TORCH_LIBRARY registration in csrc/ops; the module itself
// is empty (the ops live in torch.ops.raft_msf).
#include <Python.h>

extern "C" {
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", "raft_msf compiled ops (see torch.ops.raft_msf)", -1, nullptr};
  return PyModule_Create(&module_def);
}
}
