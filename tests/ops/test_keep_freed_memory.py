"""keep_freed_memory: glibc's malloc keeps freed blocks, so repeated calls of a network stop page faulting.

Each case runs in a fresh interpreter: the setting is process-wide and cannot be undone."""

import os
import platform
import subprocess
import sys

import pytest

# Three calls of a small feature encoder over a 256x832 image (its 1/2-resolution maps are 3.4 MB
# each), after three warm-up calls. Measured page faults of those three calls: glibc's defaults
# 6.5 thousand, only the mmap threshold raised 27 thousand (the heap's top is then returned at
# every free), both thresholds raised none.
_SCRIPT = """
import resource, sys, torch
from raft_msf.model import BasicEncoder
from raft_msf.ops import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() is True
torch.set_num_threads(1)
encoder = BasicEncoder(64, "instance", dims=(16, 24, 32)).eval()
image = torch.rand(1, 3, 256, 832)
with torch.no_grad():
    for _ in range(3):
        encoder(image)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(3):
        encoder(image)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
@pytest.mark.skipif("asan" in os.environ.get("LD_PRELOAD", ""), reason="AddressSanitizer replaces malloc")
def test_repeated_big_tensors_stop_page_faulting():
    default, kept = _faults("default"), _faults("keep")
    assert default > 1000, f"the defaults faulted only {default} pages: the test's premise fails"
    assert kept < 0.05 * default, f"{kept} page faults with keep_freed_memory against {default} without"


def test_every_cli_command_keeps_freed_memory_first(monkeypatch, tmp_path, capsys):
    from raft_msf import cli
    from raft_msf.ops import memory

    calls = []
    monkeypatch.setattr(memory, "keep_freed_memory", lambda: calls.append("keep") or True)
    missing = tmp_path / "missing.png"
    assert cli.main(["infer", str(missing), str(missing), "--weights", str(tmp_path / "w.safetensors")]) == 2
    assert calls == ["keep"]
    assert "w.safetensors" in capsys.readouterr().err


def test_other_c_libraries_are_left_alone(monkeypatch):
    from raft_msf.ops import memory

    def no_library(*args, **kwargs):
        raise AssertionError("keep_freed_memory must not load a C library outside glibc")

    monkeypatch.setattr(memory.platform, "libc_ver", lambda: ("", ""))
    monkeypatch.setattr(memory.ctypes, "CDLL", no_library)
    assert memory.keep_freed_memory() is False
