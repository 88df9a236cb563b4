"""keep_freed_memory: glibc's malloc keeps freed blocks, so repeated same-sized tensors stop page faulting.

Each case runs in a fresh interpreter: the setting is process-wide and cannot be undone."""

import platform
import subprocess
import sys

import pytest

# Rounds of a 64 MiB tensor written once and freed: above glibc's largest dynamic mmap threshold
# (32 MiB), so with the defaults each round maps fresh pages (16,384 faults a round). Kept, the
# heap takes a few rounds to hold a free block that fits the aligned request (measured: 5-7), so
# only the last 8 of 24 rounds are counted.
_SCRIPT = """
import resource, sys, torch
from raft_msf.ops import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() is True
for _ in range(16):
    torch.empty(16 << 20).fill_(1.0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    torch.empty(16 << 20).fill_(1.0)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_repeated_big_tensors_stop_page_faulting():
    default, kept = _faults("default"), _faults("keep")
    assert default > 8 * 16384 * 0.9, f"the defaults faulted only {default} pages: the test's premise fails"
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
