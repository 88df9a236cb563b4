"""``raft-msf demo``: the whole method end to end on a 2-core CPU, with numbers that can be checked.

1. Render (or reuse) a synthetic KITTI-format dataset with exact ground truth
   (:mod:`raft_msf.data.synthetic`): a KITTI-raw tree for training and a held-out KITTI Scene
   Flow 2015 folder of different scenes for evaluation (and, with ``finetune_pairs``, a third
   folder of labelled pairs of yet other scenes for fine-tuning).
2. Score, with the KITTI 2015 protocol and metric code (:mod:`raft_msf.eval`), the untrained
   network and a trivial baseline (a constant disparity equal to the mean GT disparity, zero
   scene flow).
3. Train the small RAFT-MSF configuration self-supervised (stereo video, Self-Mono-SF losses).
4. Score the trained network the same way; optionally fine-tune it semi-supervised and score
   again. Write ``<out_dir>/report.md`` and ``report.json`` (D1, D2, Fl, SF, EPE, depth metrics,
   gradient norms, times) with pictures: inputs, predicted depth, optical flow and scene flow,
   GT, KITTI error maps, the loss curve and the per-term loss curves.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import torch

from .. import viz
from ..data.kitti2015 import Kitti2015Dataset
from ..data.synthetic import SyntheticConfig, make_synthetic
from ..eval.evaluator import evaluate_constant_baseline, evaluate_kitti2015
from ..inference import predict
from ..io_utils import atomic_write_text
from ..model import RAFTMSF, load_config
from ..train.config import load_train_config
from ..train.finetune import finetune
from ..train.trainer import TrainResult, train
from ..weights import load_weights
from .config import DemoConfig
from .report import format_report, gradient_summary, loss_curve, read_train_log, term_curves

__all__ = ["run_demo", "DEMO_TRAIN_SETTINGS", "FINETUNE_SEED_OFFSET"]

#: The demo's training recipe on top of ``train_small_cpu.yaml`` (``--set`` comes after these).
#: sf_update_scale 3 brings the step at which the network starts to predict motion forward
#: (measured: step ~200 instead of ~400 at 2 threads; docs/flow_learning.md (e)); the release's 1
#: is ``--set model.sf_update_scale=1``.
DEMO_TRAIN_SETTINGS: Tuple[str, ...] = ("model.sf_update_scale=3",)
#: The fine-tuning pairs come from the synthetic generator with seed + this offset: other scenes.
FINETUNE_SEED_OFFSET = 1000


def _synthetic_config(config: DemoConfig, seed_offset: int = 0, labelled_pairs: int = -1) -> SyntheticConfig:
    fields = dict(height=config.height, width=config.width, seed=config.seed + seed_offset)
    if labelled_pairs >= 0:  # a KITTI 2015 folder only
        return SyntheticConfig(num_sequences=0, num_kitti2015_pairs=labelled_pairs, **fields)
    return SyntheticConfig(num_sequences=config.num_sequences, frames_per_sequence=config.frames_per_sequence,
                           num_kitti2015_pairs=config.num_eval_pairs, **fields)


def _prepare_data(synthetic: SyntheticConfig, data_dir: Path) -> Tuple[float, bool]:
    """Render the dataset unless ``data_dir`` already holds one with the same config. (seconds, reused)."""
    marker = data_dir / "synthetic_config.json"
    wanted = json.dumps(dataclasses.asdict(synthetic), indent=2, sort_keys=True) + "\n"
    if marker.is_file() and marker.read_text(encoding="utf-8") == wanted:
        return 0.0, True
    start = time.perf_counter()
    make_synthetic(data_dir, synthetic)
    return time.perf_counter() - start, False


def _evaluate(model, dataset, config: DemoConfig, **kwargs) -> Dict[str, Any]:
    return evaluate_kitti2015(model, dataset, size=(config.height, config.width), iters=config.iters,
                              flip_postprocess=True, bidirectional=False, progress=False, **kwargs)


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
    max_flow = float(((gt_flow**2).sum(-1) ** 0.5).max())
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


def _train_overrides(config: DemoConfig, data_dir: Path, output_dir: Path, steps: int) -> List[str]:
    return [
        f"data.root={data_dir / 'raw'}",
        "data.split_file=train_files.txt",
        f"model={config.model}",
        f"augmentation.output_size=[{config.train_height}, {config.train_width}]",
        f"total_steps={steps}",
        f"checkpoint_every={steps}",
        f"optim.milestones=[{int(steps * 0.8)}]",
        f"optim.lr={config.lr}",
        f"batch_size={config.batch_size}",
        f"iters={config.iters}",
        f"seed={config.seed}",
        f"output_dir={output_dir}",
        "tensorboard=false",
        f"num_threads={config.threads or torch.get_num_threads()}",
        *DEMO_TRAIN_SETTINGS,
        *config.train_overrides,
    ]


def _finetune(config: DemoConfig, data_dir: Path, out_dir: Path, init_weights: Path) -> Tuple[TrainResult, float, bool]:
    """Semi-supervised fine-tuning with ``config.finetune_pairs`` labelled pairs of other scenes."""
    labelled = _synthetic_config(config, FINETUNE_SEED_OFFSET, config.finetune_pairs)
    seconds, reused = _prepare_data(labelled, data_dir / "finetune")
    overrides = _train_overrides(config, data_dir, out_dir / "finetune", config.finetune_steps) + [
        f"finetune.kitti2015_root={data_dir / 'finetune' / 'kitti2015'}",
        f"finetune.init_weights={init_weights}",
        "finetune.gt_per_batch=1",
        f"finetune.raw_per_batch={max(config.batch_size - 1, 0)}",
    ]
    return finetune(load_train_config("train_small_cpu.yaml", overrides)), seconds, reused


def _training_summary(result: TrainResult, overrides: Sequence[str]) -> Dict[str, Any]:
    history = result.loss_history
    records = read_train_log(result.log_path)
    return {
        "steps": result.final_step,
        "first_loss": history[0][1] if history else float("nan"),
        "final_loss": history[-1][1] if history else float("nan"),
        "loss_history": history,
        "weights": str(result.weights_path),
        "overrides": list(overrides),
        "gradients": gradient_summary(records),
        "log": str(result.log_path),
    }


def run_demo(config: DemoConfig) -> Dict[str, Any]:
    """Run the demo; returns the report dict (also written to ``<out_dir>/report.json``)."""
    total_start = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    out_dir = Path(config.out_dir)
    data_dir = Path(config.data_dir) if config.data_dir else out_dir / "data"
    pictures_dir = out_dir / "pictures"
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = 5 if config.finetune_pairs else 4

    print(f"[1/{stages}] synthetic KITTI-format data in {data_dir}")
    data_seconds, reused = _prepare_data(_synthetic_config(config), data_dir)
    dataset = Kitti2015Dataset(data_dir / "kitti2015")
    train_split = data_dir / "raw" / "train_files.txt"
    train_pairs = sum(1 for line in train_split.read_text().splitlines() if line.strip())

    print(f"[2/{stages}] scoring the untrained network and the trivial baseline")
    start = time.perf_counter()
    torch.manual_seed(config.seed)
    untrained = RAFTMSF.from_config(dataclasses.replace(load_config(config.model), iters=config.iters))
    before = _evaluate(untrained, dataset, config)
    baseline = evaluate_constant_baseline(dataset, size=(config.height, config.width), progress=False)
    eval_before = time.perf_counter() - start

    print(f"[3/{stages}] self-supervised training, {config.train_steps} steps")
    overrides = _train_overrides(config, data_dir, out_dir / "train", config.train_steps)
    start = time.perf_counter()
    result = train(load_train_config("train_small_cpu.yaml", overrides))
    train_seconds = time.perf_counter() - start

    print(f"[4/{stages}] scoring the trained network")
    start = time.perf_counter()
    trained = load_weights(result.weights_path)
    after = _evaluate(trained, dataset, config, error_map_dir=out_dir / "error_maps",
                      error_map_indices=(config.picture_pair,), json_path=out_dir / "eval_trained.json")
    eval_after = time.perf_counter() - start
    seconds = {"data": data_seconds, "eval_before": eval_before, "train": train_seconds, "eval_after": eval_after}

    report: Dict[str, Any] = {
        "config": dataclasses.asdict(config),
        "data": {"dir": str(data_dir), "reused": reused, "train_pairs": train_pairs, "eval_pairs": len(dataset)},
        "untrained": before["metrics"],
        "baseline": baseline["metrics"],
        "trained": after["metrics"],
        "training": _training_summary(result, DEMO_TRAIN_SETTINGS + config.train_overrides),
    }
    shown = trained
    if config.finetune_pairs:
        print(f"[5/{stages}] semi-supervised fine-tuning with {config.finetune_pairs} labelled pairs, "
              f"{config.finetune_steps} steps, and its score")
        start = time.perf_counter()
        ft_result, ft_data_seconds, _ = _finetune(config, data_dir, out_dir, result.weights_path)
        seconds["finetune"] = time.perf_counter() - start
        seconds["data"] += ft_data_seconds
        start = time.perf_counter()
        shown = load_weights(ft_result.weights_path)
        report["finetuned"] = _evaluate(shown, dataset, config, json_path=out_dir / "eval_finetuned.json")["metrics"]
        seconds["eval_finetuned"] = time.perf_counter() - start
        report["finetune"] = _training_summary(ft_result, ())

    report["pictures"] = _pictures(shown, dataset, config, pictures_dir)
    viz.save_rgb_png(pictures_dir / "loss_curve.png", loss_curve(result.loss_history))
    viz.save_rgb_png(pictures_dir / "loss_terms.png", term_curves(read_train_log(result.log_path)))
    report["threads"] = torch.get_num_threads()
    seconds["total"] = time.perf_counter() - total_start
    report["seconds"] = seconds
    atomic_write_text(out_dir / "report.json", json.dumps(report, indent=2) + "\n")
    markdown = format_report(report)
    atomic_write_text(out_dir / "report.md", markdown)
    print(markdown)
    return report
