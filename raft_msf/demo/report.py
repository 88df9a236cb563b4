"""The demo's report: the Markdown table and text, the loss-curve pictures, the training-log summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import cv2
import numpy as np

__all__ = [
    "REPORT_METRICS",
    "TERM_CURVES",
    "read_train_log",
    "loss_curve",
    "term_curves",
    "gradient_summary",
    "format_report",
]

#: Metrics shown in the report table, in this order (keys of the evaluator's "metrics").
REPORT_METRICS = ("D1-all", "D2-all", "Fl-all", "SF-all", "Fl-EPE", "abs_rel", "sq_rel", "rmse", "a1")
#: Loss terms drawn one panel each (keys of the training log, as SelfSupSceneFlowLoss names them).
TERM_CURVES = (
    ("disp", "L_D (disparity: photometric + smoothness)"),
    ("sf_image", "scene flow: image term"),
    ("sf_points", "scene flow: 3-D point term"),
    ("sf_smooth", "scene flow: 3-D smoothness term"),
)
#: Size of one curve panel (width, height) in pixels, and its margin.
CURVE_SIZE = (640, 240)
CURVE_MARGIN = 40
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BLACK = (0, 0, 0)
_LINE = (31, 119, 180)
_FRAME = (200, 200, 200)


def read_train_log(path: Path) -> List[Dict[str, Any]]:
    """The ``kind == "train"`` records of a trainer's ``train_log.jsonl``, in order."""
    records = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if rec.get("kind") == "train":
                records.append(rec)
    return records


def _panel(steps: np.ndarray, values: np.ndarray, title: str) -> np.ndarray:
    """One RGB panel: ``values`` (log10 scale) against ``steps``, the range printed at the left."""
    width, height = CURVE_SIZE
    m = CURVE_MARGIN
    canvas = np.full((height, width, 3), 255, np.uint8)
    cv2.rectangle(canvas, (m, m), (width - m, height - m), _FRAME, 1)
    cv2.putText(canvas, title, (m, m - 12), _FONT, 0.5, _BLACK, 1, cv2.LINE_AA)
    if len(steps) < 2:
        return canvas
    logs = np.log10(np.maximum(values, 1e-12))
    lo, hi = logs.min(), logs.max()
    span = max(hi - lo, 1e-6)
    xs = m + (steps - steps[0]) / max(steps[-1] - steps[0], 1) * (width - 2 * m)
    ys = height - m - (logs - lo) / span * (height - 2 * m)
    cv2.polylines(canvas, [np.stack([xs, ys], 1).round().astype(np.int32)], False, _LINE, 2, cv2.LINE_AA)
    cv2.putText(canvas, f"{10 ** hi:.3g}", (2, m + 4), _FONT, 0.4, _BLACK, 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{10 ** lo:.3g}", (2, height - m), _FONT, 0.4, _BLACK, 1, cv2.LINE_AA)
    cv2.putText(canvas, f"step {int(steps[0])}", (m, height - 12), _FONT, 0.4, _BLACK, 1, cv2.LINE_AA)
    cv2.putText(canvas, f"step {int(steps[-1])}", (width - m - 70, height - 12), _FONT, 0.4, _BLACK, 1, cv2.LINE_AA)
    return canvas


def loss_curve(history: Sequence[Tuple[int, float]]) -> np.ndarray:
    """An RGB picture of the training loss (log scale) against the step."""
    steps = np.array([s for s, _ in history], np.float64)
    values = np.array([v for _, v in history], np.float64)
    return _panel(steps, values, "training loss (log10)")


def term_curves(records: Sequence[Dict[str, Any]]) -> np.ndarray:
    """The loss terms of :data:`TERM_CURVES` (each on its own log scale), panels stacked vertically."""
    steps = np.array([r["step"] for r in records], np.float64)
    panels = []
    for key, title in TERM_CURVES:
        values = np.array([r.get(key, np.nan) for r in records], np.float64)
        keep = np.isfinite(values)
        panels.append(_panel(steps[keep], values[keep], f"{title} (log10)"))
    return np.concatenate(panels, axis=0)


def gradient_summary(records: Sequence[Dict[str, Any]]) -> Dict[str, Tuple[float, float]]:
    """{group: (mean gradient norm over the first logged tenth, over the last tenth)} from the log."""
    if not records:
        return {}
    tenth = max(1, len(records) // 10)
    groups = sorted({k[len("grad_norm."):] for r in records for k in r if k.startswith("grad_norm.")})

    def mean(rows, key):
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else float("nan")

    return {g: (mean(records[:tenth], f"grad_norm.{g}"), mean(records[-tenth:], f"grad_norm.{g}")) for g in groups}


def _table(rows: Sequence[Tuple[str, Dict[str, float]]]) -> List[str]:
    lines = ["| model | " + " | ".join(REPORT_METRICS) + " |", "| --- | " + " | ".join("---" for _ in REPORT_METRICS) + " |"]
    for label, metrics in rows:
        cells = [f"{metrics[k]:.4g}" if k in metrics else "n/a" for k in REPORT_METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def format_report(report: Dict[str, Any]) -> str:
    """The Markdown text of ``report.md`` from the report dict of :func:`raft_msf.demo.run_demo`."""
    cfg = report["config"]
    rows = [("untrained network", report["untrained"]),
            ("trivial baseline (mean GT disparity, zero motion)", report["baseline"]),
            ("trained network (self-supervised)", report["trained"])]
    if report.get("finetuned"):
        rows.append((f"fine-tuned ({cfg['finetune_pairs']} labelled pairs)", report["finetuned"]))
    tr = report["training"]
    lines = [
        "# raft_msf demo report",
        "",
        f"Synthetic KITTI-format data: {report['data']['train_pairs']} training pairs "
        f"({cfg['height']}x{cfg['width']}), {report['data']['eval_pairs']} held-out KITTI-2015-format evaluation "
        f"pairs of other scenes. Evaluation: KITTI Scene Flow 2015 protocol (outlier = > 3 px and > 5 %, pooled "
        f"over all valid pixels), flip post-processing, {cfg['iters']} iterations. Preset: {cfg['preset']}.",
        "",
        *_table(rows),
        "",
        "D1/D2/Fl/SF-all in %, Fl-EPE in px; abs_rel, sq_rel, rmse (m) and a1 (δ < 1.25) are the depth metrics on "
        "the disp_occ_0 pixels. The trivial baseline predicts the dataset's mean GT disparity everywhere and zero "
        "scene flow, so its Fl-all and Fl-EPE are those of predicting no motion.",
        "",
        f"Training: {tr['steps']} steps, batch {cfg['batch_size']} at {cfg['train_height']}x{cfg['train_width']}, "
        f"final loss {tr['final_loss']:.4g} (first {tr['first_loss']:.4g}); torch threads: {report['threads']}; "
        f"training-config overrides: {', '.join(tr['overrides']) or 'none'}.",
        "",
    ]
    if tr.get("gradients"):
        lines += ["Gradient norm per part (mean over the first / last tenth of the logged steps, before clipping):", "",
                  "| part | first | last |", "| --- | --- | --- |"]
        lines += [f"| {g} | {a:.3g} | {b:.3g} |" for g, (a, b) in tr["gradients"].items()]
        lines.append("")
    if report.get("finetune"):
        ft = report["finetune"]
        lines += [f"Fine-tuning: {ft['steps']} steps from the self-supervised weights, {cfg['finetune_pairs']} labelled "
                  f"pairs (scenes disjoint from training and evaluation), final loss {ft['final_loss']:.4g}.", ""]
    t = report["seconds"]
    timing = (f"Time: data {t['data']:.1f} s{' (reused)' if report['data']['reused'] else ''}, evaluation before "
              f"{t['eval_before']:.1f} s, training {t['train']:.1f} s, evaluation after {t['eval_after']:.1f} s")
    if "finetune" in t:
        timing += f", fine-tuning {t['finetune']:.1f} s and its evaluation {t['eval_finetuned']:.1f} s"
    lines += [
        timing + f", total {t['total']:.1f} s.",
        "",
        f"Pictures (evaluation pair {cfg['picture_pair']}): "
        + ", ".join(f"[{n}](pictures/{n})" for n in report["pictures"])
        + "; loss curve: [loss_curve.png](pictures/loss_curve.png); loss terms: "
        "[loss_terms.png](pictures/loss_terms.png); KITTI error maps: `error_maps/`.",
        "",
    ]
    return "\n".join(lines)
