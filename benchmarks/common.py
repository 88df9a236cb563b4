"""Benchmark helpers: timing with torch.utils.benchmark, metadata, peak memory, atomic JSON."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.utils.benchmark as tbench

ROOT = Path(__file__).resolve().parents[1]


#: The clock of measure(): wall time, or (``use_cpu_time()``) the process's CPU time, which on a
#: machine shared with other jobs leaves out the time this process waited for a core. CPU time
#: equals wall time only for one thread, so use_cpu_time() requires torch.get_num_threads() == 1.
_CLOCK = {"timer": time.perf_counter, "name": "wall"}


def use_cpu_time() -> None:
    """Time with time.process_time (single-threaded runs on a shared machine)."""
    if torch.get_num_threads() != 1:
        raise RuntimeError(f"CPU-time measurement needs 1 torch thread, got {torch.get_num_threads()}")
    _CLOCK.update(timer=time.process_time, name="process_cpu")


def clock_name() -> str:
    return _CLOCK["name"]


def measure(fn: Callable[[], object], min_run_time: float = 0.5) -> Dict[str, float]:
    """Median and IQR (seconds) of ``fn`` from Timer.blocked_autorange after one warm-up call."""
    fn()
    m = tbench.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads(),
                     timer=_CLOCK["timer"]).blocked_autorange(min_run_time=min_run_time)
    return {"median_s": m.median, "iqr_s": m.iqr, "runs": len(m.times)}


#: /proc/cpuinfo flags that decide which kernel copy and which conv paths a host gets.
ISA_FLAGS = ("sse4_2", "avx2", "fma", "avx512f", "avx512vl", "avx512bw", "avx512dq", "avx512_bf16", "avx512_fp16",
             "avx512_vnni", "amx_tile", "amx_bf16")


def cpu_info() -> Dict[str, object]:
    """CPU model, the ISA flags above that it has, and the kernel copy raft_msf selected."""
    from raft_msf.ops import cpu_capability, supported_cpu_capabilities

    model, flags = platform.processor(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and model == platform.processor():
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return {
        "cpu_model": model,
        "isa_flags": [f for f in ISA_FLAGS if f in flags],
        "kernel_isa": cpu_capability(),
        "kernel_isas_supported": list(supported_cpu_capabilities()),
    }


def cpu_jiffies() -> Optional[Tuple[int, int]]:
    """(steal, total) CPU time of the whole machine so far, in jiffies, from /proc/stat; None off Linux.

    Steal is the time a virtual machine's CPUs were ready but the hypervisor ran something else:
    the noise of a shared host that a benchmark's own clocks cannot see.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        # user nice system idle iowait irq softirq steal (guest time is inside user)
        values = [int(v) for v in fields[1:9]]
    except (OSError, ValueError):
        return None
    if not fields or fields[0] != "cpu" or len(values) < 8:
        return None
    return values[7], sum(values)


#: The machine's CPU time when this module was imported: the start of a benchmark run.
_START_JIFFIES = cpu_jiffies()


def steal_share_since_start() -> Optional[float]:
    """Share of the machine's CPU time stolen by the hypervisor since this module was imported, or None."""
    now = cpu_jiffies()
    if now is None or _START_JIFFIES is None or now[1] <= _START_JIFFIES[1]:
        return None
    return round((now[0] - _START_JIFFIES[0]) / (now[1] - _START_JIFFIES[1]), 4)


def metadata() -> Dict[str, object]:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout)
    except OSError:
        commit, dirty = "unknown", None
    return {
        "git_commit": commit,
        "git_dirty": dirty,
        "torch": torch.__version__,
        "num_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "cpu_steal_share": steal_share_since_start(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "clock": clock_name(),
        **cpu_info(),
    }


def max_rss_bytes() -> int:
    """Peak resident set size of this process so far.

    Linux: VmHWM from /proc/self/status (reset at exec; ru_maxrss is not: a child started by a
    large parent inherits the parent's peak). Elsewhere: ru_maxrss (KiB on Linux).
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def write_json_atomic(path: Path, data: object) -> None:
    """Write JSON to a temporary file in the target folder, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
