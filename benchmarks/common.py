"""Benchmark helpers: timing with torch.utils.benchmark, metadata, peak memory, atomic JSON."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import tempfile
from pathlib import Path
from typing import Callable, Dict

import torch
import torch.utils.benchmark as tbench

ROOT = Path(__file__).resolve().parents[1]


def measure(fn: Callable[[], object], min_run_time: float = 0.5) -> Dict[str, float]:
    """Median and IQR (seconds) of ``fn`` from Timer.blocked_autorange after one warm-up call."""
    fn()
    m = tbench.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads()).blocked_autorange(
        min_run_time=min_run_time
    )
    return {"median_s": m.median, "iqr_s": m.iqr, "runs": len(m.times)}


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
        "python": platform.python_version(),
        "machine": platform.machine(),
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
