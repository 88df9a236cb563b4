"""Bandwidth floors of the correlation lookups: the bytes one lookup moves and the host's stream bandwidth.

A lookup reads, per query and level, the rows of its (K+1) x (K+1) window lattice that lie in
the map (one or two 64-byte cache lines each: K + 1 floats at an arbitrary offset), and writes
its output once. Its bandwidth floor is those bytes at the host's stream bandwidth, measured in
the same run (a copy and a sum of a buffer larger than the last-level cache, medians). The
floor ignores latency, page walks and compute: a kernel at its floor is bound by DRAM alone.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Dict, Sequence, Tuple

import torch

#: Bytes of a cache line on x86-64 and AArch64 hosts.
CACHE_LINE = 64
#: Buffer of the stream measurement: 8x a 32 MiB L3 (this project's AMD EPYC host), so it streams from DRAM.
STREAM_MIB = 256
#: Timed repetitions of each stream kernel (their median is reported).
STREAM_REPS = 7


def stream_bandwidth(mib: int = STREAM_MIB, reps: int = STREAM_REPS) -> Dict[str, float]:
    """Median copy and sum bandwidth (bytes/s) of a ``mib`` MiB float32 buffer with torch's threads.

    copy counts the bytes read plus the bytes written (STREAM's rule), sum the bytes read.
    """
    if mib < 1 or reps < 1:
        raise ValueError(f"stream_bandwidth needs mib >= 1 and reps >= 1, got mib={mib}, reps={reps}")
    n = mib * 2**20 // 4
    src, dst = torch.ones(n), torch.zeros(n)  # written once here: no page faults in the timed calls
    copy_t, sum_t = [], []
    dst.copy_(src)
    src.sum()
    for _ in range(reps):  # interleaved, so both see the same load
        t0 = time.perf_counter()
        dst.copy_(src)
        copy_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        src.sum()
        sum_t.append(time.perf_counter() - t0)
    nbytes = n * 4
    copy_bw, sum_bw = 2 * nbytes / statistics.median(copy_t), nbytes / statistics.median(sum_t)
    return {"buffer_mib": mib, "reps": reps, "threads": torch.get_num_threads(), "copy_bytes_per_s": copy_bw,
            "sum_bytes_per_s": sum_bw, "stream_bytes_per_s": max(copy_bw, sum_bw),
            "load_average": os.getloadavg()}


def _row_lines(first_elem: torch.Tensor, last_elem: torch.Tensor, itemsize: int) -> Tuple[int, int]:
    """(lines summed over rows, distinct lines) of element ranges [first, last] (int64 tensors)."""
    a = first_elem * itemsize // CACHE_LINE
    b = last_elem * itemsize // CACHE_LINE
    per_row = b - a + 1
    if per_row.numel() == 0:
        return 0, 0
    span = int(per_row.max())
    lines = a[:, None] + torch.arange(span)[None, :]
    lines = lines[lines <= b[:, None]]
    return int(per_row.sum()), int(torch.unique(lines).numel())


def _window_origin(c: torch.Tensor, size: int, radius: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """(active, origin) of windows centred at c in a dimension of ``size`` (the kernels' rule:
    centres further than radius + 2 outside the map, and NaN, are inactive)."""
    margin = float(radius + 2)
    active = (c >= -margin) & (c <= size + margin)
    origin = torch.floor(torch.where(active, c, torch.zeros_like(c))).long() - radius
    return active, origin


def lookup_bytes_2d(level_shapes: Sequence[Tuple[int, int]], coords: torch.Tensor, radius: int,
                    itemsize: int = 4) -> Dict[str, int]:
    """Bytes one corr_lookup moves: its lattice rows' cache lines, its output and its coords.

    Args:
        level_shapes: (h, w) of each pyramid level; level l is a contiguous (B*H1*W1, h, w) tensor
            starting on a cache line (empty_big and at::empty align to 64 bytes).
        coords: (B, 2, H1, W1) lookup centres in level-0 pixels.
        radius: window radius r (K = 2r + 1 taps per axis).
    Returns:
        lattice_rows (window rows inside the map, all levels), lattice_lines_per_row (their lines
        summed row by row), lattice_lines (distinct lines), output_bytes, coords_bytes,
        bytes_moved (distinct lines, output and coords) and bytes_moved_2_lines_per_row (two
        lines per row, the issue's upper count).
    """
    if coords.dim() != 4 or coords.shape[1] != 2:
        raise ValueError(f"coords must be (B, 2, H1, W1), got shape {tuple(coords.shape)}")
    B, _, H1, W1 = coords.shape
    K1 = 2 * radius + 2
    n = torch.arange(B * H1 * W1)
    rows = per_row = distinct = 0
    for l, (h, w) in enumerate(level_shapes):
        inv = 1.0 / 2**l
        cx = (coords[:, 0].float() * inv).reshape(-1)
        cy = (coords[:, 1].float() * inv).reshape(-1)
        ax, x0 = _window_origin(cx, w, radius)
        ay, y0 = _window_origin(cy, h, radius)
        ilo, ihi = (-x0).clamp(min=0), (w - x0).clamp(max=K1)
        ok = ax & ay & (ilo < ihi)
        firsts, lasts = [], []
        for j in range(K1):
            y = y0 + j
            sel = ok & (y >= 0) & (y < h)
            base = (n[sel] * h + y[sel]) * w + x0[sel]
            firsts.append(base + ilo[sel])
            lasts.append(base + ihi[sel] - 1)
        first, last = torch.cat(firsts), torch.cat(lasts)
        s, d = _row_lines(first, last, itemsize)
        rows, per_row, distinct = rows + first.numel(), per_row + s, distinct + d
    out = B * len(level_shapes) * (2 * radius + 1) ** 2 * H1 * W1 * itemsize
    cb = coords.numel() * itemsize
    return {"lattice_rows": rows, "lattice_lines_per_row": per_row, "lattice_lines": distinct, "output_bytes": out,
            "coords_bytes": cb, "bytes_moved": distinct * CACHE_LINE + out + cb,
            "bytes_moved_2_lines_per_row": 2 * rows * CACHE_LINE + out + cb}


def lookup_bytes_1d(level_widths: Sequence[int], coords: torch.Tensor, radius: int,
                    itemsize: int = 4) -> Dict[str, int]:
    """Bytes one corr1d_lookup moves: like lookup_bytes_2d, with one lattice row per query and level.

    Args:
        level_widths: w of each level; level l is a contiguous (B*H*W1, w) tensor.
        coords: (B, 2, H, W1) lookup centres (x used; y is the row).
        radius: window radius r (K = 2r + 1 taps).
    """
    if coords.dim() != 4 or coords.shape[1] != 2:
        raise ValueError(f"coords must be (B, 2, H, W1), got shape {tuple(coords.shape)}")
    B, _, H, W1 = coords.shape
    K1 = 2 * radius + 2
    n = torch.arange(B * H * W1)
    rows = per_row = distinct = 0
    for l, w in enumerate(level_widths):
        cx = (coords[:, 0].float() * (1.0 / 2**l)).reshape(-1)
        ax, x0 = _window_origin(cx, w, radius)
        ilo, ihi = (-x0).clamp(min=0), (w - x0).clamp(max=K1)
        ok = ax & (ilo < ihi)
        base = n[ok] * w + x0[ok]
        s, d = _row_lines(base + ilo[ok], base + ihi[ok] - 1, itemsize)
        rows, per_row, distinct = rows + int(ok.sum()), per_row + s, distinct + d
    out = B * len(level_widths) * (2 * radius + 1) * H * W1 * itemsize
    cb = B * H * W1 * itemsize  # the x plane
    return {"lattice_rows": rows, "lattice_lines_per_row": per_row, "lattice_lines": distinct, "output_bytes": out,
            "coords_bytes": cb, "bytes_moved": distinct * CACHE_LINE + out + cb,
            "bytes_moved_2_lines_per_row": 2 * rows * CACHE_LINE + out + cb}


def floor_figures(moved: Dict[str, int], stream: Dict[str, float], timings: Dict[str, float]) -> Dict[str, object]:
    """The floor of a lookup and each timed kernel's multiple of it.

    Args:
        moved: lookup_bytes_2d / lookup_bytes_1d of the config.
        stream: stream_bandwidth() of the run.
        timings: name -> median seconds of a lookup forward (e.g. one per kernel copy).
    Returns:
        moved plus floor_s (bytes_moved at the stream bandwidth), floor_s_2_lines_per_row, and per
        timing its time_over_floor (median / floor_s; 1 is bandwidth-bound), the same over the
        two-lines floor, and floor_share (floor_s / median: the share of its time the floor explains).
    """
    bw = stream["stream_bytes_per_s"]
    floor_s, floor2 = moved["bytes_moved"] / bw, moved["bytes_moved_2_lines_per_row"] / bw
    per = {name: {"median_s": t, "time_over_floor": t / floor_s, "time_over_floor_2_lines_per_row": t / floor2,
                  "floor_share": floor_s / t} for name, t in timings.items()}
    return {**moved, "stream_bytes_per_s": bw, "floor_s": floor_s, "floor_s_2_lines_per_row": floor2, "kernels": per}


def print_floor(name: str, fl: Dict[str, object]) -> None:
    print(f"floor ({name}): {fl['lattice_rows']} lattice rows, {fl['lattice_lines']} distinct lines "
          f"({fl['lattice_lines_per_row']} row by row) + {fl['output_bytes'] / 1e6:.1f} MB output "
          f"= {fl['bytes_moved'] / 1e6:.1f} MB ({fl['bytes_moved_2_lines_per_row'] / 1e6:.1f} MB at 2 lines/row); "
          f"at {fl['stream_bytes_per_s'] / 1e9:.1f} GB/s: {fl['floor_s'] * 1e3:.2f} ms "
          f"({fl['floor_s_2_lines_per_row'] * 1e3:.2f} ms)")
    for k, v in fl["kernels"].items():
        print(f"  {k:28s} {v['median_s'] * 1e3:8.2f} ms = {v['time_over_floor']:5.2f}x floor "
              f"({v['time_over_floor_2_lines_per_row']:5.2f}x the 2-lines floor)")
