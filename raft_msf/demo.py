"""``raft-msf demo``: the whole method end to end on a 2-core CPU, with numbers that can be checked.

1. Render (or reuse) a synthetic KITTI-format dataset with exact ground truth
   (:mod:`raft_msf.data.synthetic`): a KITTI-raw tree for training and a held-out KITTI Scene
   Flow 2015 folder of different scenes for evaluation.
2. Score, with the KITTI 2015 protocol and metric code (:mod:`raft_msf.eval`), the untrained
   network and a trivial baseline (a constant disparity equal to the mean GT disparity, zero
   scene flow).
3. Train the small RAFT-MSF configuration self-supervised (stereo video, Self-Mono-SF losses).
4. Score the trained network the same way and write ``<out_dir>/report.md`` and ``report.json``
   (D1, D2, Fl, SF, EPE, depth metrics, times) with pictures: inputs, predicted depth, optical
   flow and scene flow, GT, KITTI error maps, the loss curve.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import cv2
import numpy as np
import torch

from .data.kitti2015 import Kitti2015Dataset
from .data.synthetic import SyntheticConfig, make_synthetic
from .eval.evaluator import evaluate_constant_baseline, evaluate_kitti2015
from .inference import predict
from .io_utils import atomic_write_text
from .model import RAFTMSF, load_config
from .train.config import load_train_config
from .train.trainer import train
from .weights import load_weights
from . import viz

__all__ = ["DemoConfig", "run_demo"]

#: Metrics shown in the report table, in this order (keys of the evaluator's "metrics").
REPORT_METRICS = ("D1-all", "D2-all", "Fl-all", "SF-all", "Fl-EPE", "abs_rel", "sq_rel", "rmse", "a1")
#: Size of the loss-curve picture (width, height) in pixels.
CURVE_SIZE = (640, 320)


@dataclass
class DemoConfig:
    """Options of ``raft-msf demo`` (each field is a command-line option of the same name).

    The defaults finish in about a quarter of an hour on 2 CPU cores; raise ``train_steps``,
    the data sizes or the image size for a longer, better run.
    """

    out_dir: str = "demo_out"
    data_dir: str = ""  # "" means <out_dir>/data; reused when it holds the same synthetic config
    height: int = 128
    width: int = 416
    num_sequences: int = 6
    frames_per_sequence: int = 12
    num_eval_pairs: int = 16
    train_height: int = 96  # training resolution (the augmentation crops and resizes to it)
    train_width: int = 320
    train_steps: int = 500
    batch_size: int = 2
    iters: int = 4
    lr: float = 2e-4
    model: str = "small"  # a model preset (small, raft_msf) or a model YAML
    seed: int = 0
    threads: int = 0  # 0: torch's default
    picture_pair: int = 0  # which evaluation pair the pictures show

    def __post_init__(self) -> None:
        for name in ("height", "width", "train_height", "train_width"):
            value = getattr(self, name)
            if value < 64 or value % 8:
                raise ValueError(f"demo {name} must be a multiple of 8 and >= 64, got {value}")
        for name in ("num_sequences", "num_eval_pairs", "train_steps", "batch_size", "iters"):
            if getattr(self, name) < 1:
                raise ValueError(f"demo {name} must be >= 1, got {getattr(self, name)}")
        if self.frames_per_sequence < 2:
            raise ValueError(f"demo frames_per_sequence must be >= 2, got {self.frames_per_sequence}")
        if not 0 <= self.picture_pair < self.num_eval_pairs:
            raise ValueError(f"demo picture_pair must be in [0, {self.num_eval_pairs}), got {self.picture_pair}")
        if self.threads < 0:
            raise ValueError(f"demo threads must be >= 0, got {self.threads}")


def _synthetic_config(config: DemoConfig) -> SyntheticConfig:
    return SyntheticConfig(
        height=config.height,
        width=config.width,
        num_sequences=config.num_sequences,
        frames_per_sequence=config.frames_per_sequence,
        num_kitti2015_pairs=config.num_eval_pairs,
        seed=config.seed,
    )


def _prepare_data(config: DemoConfig, data_dir: Path) -> Tuple[float, bool]:
    """Render the dataset unless ``data_dir`` already holds one with the same config. (seconds, reused)."""
    synthetic = _synthetic_config(config)
    marker = data_dir / "synthetic_config.json"
    wanted = json.dumps(dataclasses.asdict(synthetic), indent=2, sort_keys=True) + "\n"
    if marker.is_file() and marker.read_text(encoding="utf-8") == wanted:
        return 0.0, True
    start = time.perf_counter()
    make_synthetic(data_dir, synthetic)
    return time.perf_counter() - start, False


def _evaluate(model, dataset, config: DemoConfig, **kwargs) -> Dict[str, Any]:
    return evaluate_kitti2015(
        model,
        dataset,
        size=(config.height, config.width),
        iters=config.iters,
        flip_postprocess=True,
        bidirectional=False,
        progress=False,
        **kwargs,
    )


def _loss_curve(history: Sequence[Tuple[int, float]]) -> np.ndarray:
    """An RGB picture of the training loss (log scale) against the step."""
    width, height = CURVE_SIZE
    margin = 40
    canvas = np.full((height, width, 3), 255, np.uint8)
    if len(history) < 2:
        return canvas
    steps = np.array([s for s, _ in history], np.float64)
    losses = np.log10(np.maximum(np.array([v for _, v in history], np.float64), 1e-12))
    lo, hi = losses.min(), losses.max()
    span = max(hi - lo, 1e-6)
    xs = margin + (steps - steps[0]) / max(steps[-1] - steps[0], 1) * (width - 2 * margin)
    ys = height - margin - (losses - lo) / span * (height - 2 * margin)
    cv2.rectangle(canvas, (margin, margin), (width - margin, height - margin), (200, 200, 200), 1)
    cv2.polylines(canvas, [np.stack([xs, ys], 1).round().astype(np.int32)], False, (31, 119, 180), 2, cv2.LINE_AA)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(canvas, "training loss (log10)", (margin, margin - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{10 ** hi:.3g}", (2, margin + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{10 ** lo:.3g}", (2, height - margin), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"step {int(steps[0])}", (margin, height - 12), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"step {int(steps[-1])}", (width - margin - 70, height - 12), font, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    return canvas


def _pictures(model, dataset, config: DemoConfig, out_dir: Path) -> List[str]:
    """Inputs, predictions and GT of one evaluation pair; returns the written file names."""
    sample = dataset[config.picture_pair]
    image1 = sample.image1.permute(1, 2, 0).numpy()
    image2 = sample.image2.permute(1, 2, 0).numpy()
    pred = predict(model, image1, image2, sample.K.numpy(), size=(config.height, config.width), flip_postprocess=True,
                   iters=config.iters)
    gt_disp = sample.gt["disp_occ_0"]
    vmax = float(gt_disp[sample.gt_valid["disp_occ_0"]].max())
    gt_flow = sample.gt["flow_occ"]
    max_flow = float(np.linalg.norm(gt_flow, axis=-1).max())
    panels = [
        ("image t", image1),
        ("image t+1", image2),
        ("predicted disparity", viz.disparity_to_color(pred.disparity_px, vmax=vmax)),
        ("GT disparity", viz.disparity_to_color(gt_disp, vmax=vmax)),
        ("predicted optical flow", viz.flow_to_color(pred.optical_flow_px, max_flow=max_flow)),
        ("GT optical flow", viz.flow_to_color(gt_flow, max_flow=max_flow)),
        ("predicted depth", viz.depth_to_color(pred.depth_m)),
        ("predicted scene flow", viz.scene_flow_to_color(pred.scene_flow_m)),
    ]
    written = []
    for title, rgb in panels:
        name = f"{title.replace(' ', '_')}.png"
        viz.save_rgb_png(out_dir / name, rgb)
        written.append(name)
    viz.save_rgb_png(out_dir / "overview.png", viz.overview_image(panels, columns=2))
    return ["overview.png"] + written


def _format_report(report: Dict[str, Any]) -> str:
    rows = [("untrained network", report["untrained"]), ("trivial baseline", report["baseline"]),
            ("trained network", report["trained"])]
    lines = [
        "# raft_msf demo report",
        "",
        f"Synthetic KITTI-format data: {report['data']['train_pairs']} training pairs "
        f"({report['config']['height']}x{report['config']['width']}), {report['data']['eval_pairs']} held-out "
        f"KITTI-2015-format evaluation pairs of other scenes. Evaluation: KITTI Scene Flow 2015 protocol "
        "(outlier = > 3 px and > 5 %, pooled over all valid pixels), flip post-processing, "
        f"{report['config']['iters']} iterations.",
        "",
        "| model | " + " | ".join(REPORT_METRICS) + " |",
        "| --- | " + " | ".join("---" for _ in REPORT_METRICS) + " |",
    ]
    for label, metrics in rows:
        cells = [f"{metrics[k]:.4g}" if k in metrics else "n/a" for k in REPORT_METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    t = report["seconds"]
    lines += [
        "",
        "D1/D2/Fl/SF-all in %, Fl-EPE in px; abs_rel, sq_rel, rmse (m) and a1 (δ < 1.25) are the depth "
        "metrics on the disp_occ_0 pixels. The trivial baseline predicts the dataset's mean GT disparity "
        "everywhere and zero scene flow.",
        "",
        f"Training: {report['training']['steps']} steps, batch {report['config']['batch_size']}, final loss "
        f"{report['training']['final_loss']:.4g} (first {report['training']['first_loss']:.4g}); "
        f"torch threads: {report['threads']}.",
        "",
        f"Time: data {t['data']:.1f} s{' (reused)' if report['data']['reused'] else ''}, "
        f"evaluation before {t['eval_before']:.1f} s, training {t['train']:.1f} s, evaluation after "
        f"{t['eval_after']:.1f} s, total {t['total']:.1f} s.",
        "",
        f"Pictures (evaluation pair {report['config']['picture_pair']}): "
        + ", ".join(f"[{n}](pictures/{n})" for n in report["pictures"])
        + "; loss curve: [loss_curve.png](pictures/loss_curve.png); KITTI error maps: `error_maps/`.",
        "",
    ]
    return "\n".join(lines)


def run_demo(config: DemoConfig) -> Dict[str, Any]:
    """Run the demo; returns the report dict (also written to ``<out_dir>/report.json``)."""
    total_start = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    out_dir = Path(config.out_dir)
    data_dir = Path(config.data_dir) if config.data_dir else out_dir / "data"
    pictures_dir = out_dir / "pictures"
    out_dir.mkdir(parents=True, exist_ok=True)

    print(f"[1/4] synthetic KITTI-format data in {data_dir}")
    data_seconds, reused = _prepare_data(config, data_dir)
    dataset = Kitti2015Dataset(data_dir / "kitti2015")
    train_split = data_dir / "raw" / "train_files.txt"
    train_pairs = sum(1 for line in train_split.read_text().splitlines() if line.strip())

    print("[2/4] scoring the untrained network and the trivial baseline")
    start = time.perf_counter()
    torch.manual_seed(config.seed)
    untrained = RAFTMSF.from_config(dataclasses.replace(load_config(config.model), iters=config.iters))
    before = _evaluate(untrained, dataset, config)
    baseline = evaluate_constant_baseline(dataset, size=(config.height, config.width), progress=False)
    eval_before = time.perf_counter() - start

    print(f"[3/4] self-supervised training, {config.train_steps} steps")
    train_config = load_train_config(
        "train_small_cpu.yaml",
        [
            f"data.root={data_dir / 'raw'}",
            "data.split_file=train_files.txt",
            f"model={config.model}",
            f"augmentation.output_size=[{config.train_height}, {config.train_width}]",
            f"total_steps={config.train_steps}",
            f"checkpoint_every={config.train_steps}",
            f"optim.milestones=[{int(config.train_steps * 0.8)}]",
            f"optim.lr={config.lr}",
            f"batch_size={config.batch_size}",
            f"iters={config.iters}",
            f"seed={config.seed}",
            f"output_dir={out_dir / 'train'}",
            "tensorboard=false",
            f"num_threads={config.threads or torch.get_num_threads()}",
        ],
    )
    start = time.perf_counter()
    result = train(train_config)
    train_seconds = time.perf_counter() - start

    print("[4/4] scoring the trained network")
    start = time.perf_counter()
    trained = load_weights(result.weights_path)
    after = _evaluate(trained, dataset, config, error_map_dir=out_dir / "error_maps",
                      error_map_indices=(config.picture_pair,), json_path=out_dir / "eval_trained.json")
    eval_after = time.perf_counter() - start

    pictures = _pictures(trained, dataset, config, pictures_dir)
    viz.save_rgb_png(pictures_dir / "loss_curve.png", _loss_curve(result.loss_history))
    history = result.loss_history
    report = {
        "config": dataclasses.asdict(config),
        "data": {"dir": str(data_dir), "reused": reused, "train_pairs": train_pairs, "eval_pairs": len(dataset)},
        "untrained": before["metrics"],
        "baseline": baseline["metrics"],
        "trained": after["metrics"],
        "training": {
            "steps": result.final_step,
            "first_loss": history[0][1] if history else float("nan"),
            "final_loss": history[-1][1] if history else float("nan"),
            "loss_history": history,
            "weights": str(result.weights_path),
        },
        "threads": torch.get_num_threads(),
        "pictures": pictures,
        "seconds": {
            "data": data_seconds,
            "eval_before": eval_before,
            "train": train_seconds,
            "eval_after": eval_after,
            "total": time.perf_counter() - total_start,
        },
    }
    atomic_write_text(out_dir / "report.json", json.dumps(report, indent=2) + "\n")
    markdown = _format_report(report)
    atomic_write_text(out_dir / "report.md", markdown)
    print(markdown)
    return report
