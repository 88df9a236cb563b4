"""The ``raft-msf`` command: infer, make-synthetic, train, finetune, eval, submit, demo.

Every sub-command is a thin layer over a library function; options map 1:1 to that
function's keyword arguments (or, for ``make-synthetic`` and ``demo``, to the fields of the
config dataclass, generated from it so that the two never drift apart).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import typing
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

__all__ = ["main", "build_parser"]

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm")


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


# ---- options generated from dataclasses ------------------------------------------------------
def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, skip: Sequence[str] = (),
                            omit_unset: bool = False) -> None:
    """Add one ``--field-name`` option per field of dataclass ``cls`` (default: the field's default).

    With ``omit_unset`` an option the user does not give is left out of the namespace (so that a
    preset can supply it); the help still shows the field's default.
    """
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        kind = hints[field.name]
        option = "--" + field.name.replace("_", "-")
        default = field.default if field.default is not dataclasses.MISSING else None
        value = argparse.SUPPRESS if omit_unset else default
        if kind is bool:
            parser.add_argument(option, type=_parse_bool, default=value, metavar="BOOL", help=f"(default: {default})")
        elif kind in (int, float, str):
            parser.add_argument(option, type=kind, default=value, help=f"(default: {default})")
        else:
            raise TypeError(f"{cls.__name__}.{field.name}: unsupported option type {kind}")


def dataclass_from_args(cls: type, args: argparse.Namespace, **extra: Any):
    """Build ``cls`` from the options added by :func:`add_dataclass_arguments`."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    values.update(extra)
    try:
        return cls(**values)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc


# ---- shared helpers ----------------------------------------------------------------------------
def _set_threads(threads: Optional[int]) -> None:
    import torch

    if threads is not None:
        if threads < 1:
            raise CLIError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)


def _load_model(weights: Optional[str], model_config: Optional[str], device: str):
    """The model from safetensors weights, or a randomly initialised one (with a loud warning)."""
    from .model import RAFTMSF, RAFTMSFConfig
    from .weights import load_weights

    if weights is not None:
        if not Path(weights).exists():
            raise CLIError(f"--weights {weights}: no such file or directory")
        return load_weights(weights, map_location=device), True
    config = RAFTMSFConfig.from_yaml(model_config) if model_config else RAFTMSFConfig()
    print(
        "WARNING: no --weights given: the network is RANDOMLY INITIALISED and its outputs are meaningless. "
        "Train one with `raft-msf train` or `raft-msf demo`.",
        file=sys.stderr,
    )
    return RAFTMSF(**dataclasses.asdict(config)).to(device), False


def _intrinsics_from_args(args: argparse.Namespace, image_wh) -> "Any":
    import numpy as np

    from .data.calibration import intrinsics_from_calib, read_calib_cam_to_cam

    manual = [args.fx, args.fy, args.cx, args.cy]
    if args.calib is not None:
        if any(v is not None for v in manual):
            raise CLIError("give either --calib or --fx/--fy/--cx/--cy, not both")
        return intrinsics_from_calib(read_calib_cam_to_cam(args.calib), camera=2)
    if any(v is None for v in manual):
        raise CLIError(
            "missing calibration: give --calib calib_cam_to_cam.txt, or all of --fx --fy --cx --cy "
            f"(the images are {image_wh[0]}x{image_wh[1]})"
        )
    if args.fx <= 0 or args.fy <= 0:
        raise CLIError(f"focal lengths must be positive, got --fx {args.fx} --fy {args.fy}")
    return np.array([[args.fx, 0.0, args.cx], [0.0, args.fy, args.cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _image_pairs(inputs: List[str]) -> List[tuple]:
    if len(inputs) == 2:
        return [(Path(inputs[0]), Path(inputs[1]))]
    folder = Path(inputs[0])
    if not folder.is_dir():
        raise CLIError(f"{folder}: expected two image files, or one folder of consecutive frames")
    frames = sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if len(frames) < 2:
        raise CLIError(f"{folder}: a sequence needs at least 2 images ({', '.join(_IMAGE_SUFFIXES)}), found {len(frames)}")
    return list(zip(frames[:-1], frames[1:]))


def _compiled_if(model, compile_model: bool, image_size, batch_size: int = 1):
    """The model as inference runs it, in eval mode: ``torch.compile(model)`` (inductor, default
    options: its freezing option gave wrong flow, benchmarks/README.md) when asked (the first call
    per input size compiles), else its frozen snapshot :func:`raft_msf.model.optimize` (made once,
    packed for the network input ``image_size`` and ``batch_size``)."""
    model.eval()
    if not compile_model:
        from .model import optimize

        return optimize(model, image_size=image_size, batch_size=batch_size)
    import torch

    return torch.compile(model)


# ---- sub-commands ------------------------------------------------------------------------------
def cmd_infer(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from .data.kitti_png import read_image, write_disparity_png, write_flow_png
    from .inference import predict
    from .io_utils import atomic_write_bytes
    from . import viz

    _set_threads(args.threads)
    pairs = _image_pairs(args.inputs)
    model, trained = _load_model(args.weights, args.model_config, args.device)
    model = _compiled_if(model, args.compile, tuple(args.size), 2 if args.flip_pp else 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    K = None
    for path1, path2 in tqdm(pairs, desc="pairs", disable=len(pairs) == 1):
        image1, image2 = read_image(path1), read_image(path2)
        if image1.shape != image2.shape:
            raise CLIError(f"{path1} is {image1.shape[1]}x{image1.shape[0]} but {path2} is {image2.shape[1]}x{image2.shape[0]}")
        if K is None:
            K = _intrinsics_from_args(args, (image1.shape[1], image1.shape[0]))
        start = time.perf_counter()
        pred = predict(model, image1, image2, K, size=tuple(args.size), flip_postprocess=args.flip_pp,
                       flip_convention=args.flip_convention)
        elapsed = time.perf_counter() - start
        stem = path1.stem
        write_disparity_png(out / "disp_0" / f"{stem}.png", pred.disparity_px)
        write_flow_png(out / "flow" / f"{stem}.png", pred.optical_flow_px)
        for name, array in (("depth", pred.depth_m), ("scene_flow", pred.scene_flow_m), ("disparity", pred.disparity_px)):
            target = out / name / f"{stem}.npy"
            target.parent.mkdir(parents=True, exist_ok=True)
            import io

            buffer = io.BytesIO()
            np.save(buffer, array.astype(np.float32))
            atomic_write_bytes(target, buffer.getvalue())
        pictures = [
            ("image 1", image1),
            ("image 2", image2),
            ("disparity", viz.disparity_to_color(pred.disparity_px)),
            ("depth", viz.depth_to_color(pred.depth_m)),
            ("optical flow", viz.flow_to_color(pred.optical_flow_px)),
            ("scene flow", viz.scene_flow_to_color(pred.scene_flow_m)),
        ]
        for title, rgb in pictures[2:]:
            viz.save_rgb_png(out / "pictures" / f"{stem}_{title.replace(' ', '_')}.png", rgb)
        viz.save_rgb_png(out / "pictures" / f"{stem}_overview.png", viz.overview_image(pictures, columns=2))
        print(f"{path1.name} -> {path2.name}: {elapsed * 1000:.0f} ms")
    if not trained:
        print("WARNING: outputs came from a randomly initialised network (no --weights).", file=sys.stderr)
    print(f"wrote {out}")
    return 0


def cmd_make_synthetic(args: argparse.Namespace) -> int:
    from .data.synthetic import SyntheticConfig, make_synthetic

    config = dataclass_from_args(SyntheticConfig, args)
    start = time.perf_counter()
    summary = make_synthetic(args.out, config)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s: {summary}")
    return 0


def _run_training(args: argparse.Namespace, finetune: bool) -> int:
    from .train.config import ConfigError, load_train_config
    from .train.distributed import exit_worker, is_distributed

    try:
        config = load_train_config(args.config, args.overrides)
    except ConfigError as exc:
        raise CLIError(str(exc)) from exc
    if finetune:
        from .train.finetune import finetune as run
    else:
        from .train.trainer import train as run
    try:
        result = run(config, resume=args.resume)
    except ConfigError as exc:
        raise CLIError(str(exc)) from exc
    if result.output_dir is not None:
        print(f"done: step {result.final_step}, weights {result.weights_path}, outputs in {result.output_dir}")
    if is_distributed():
        exit_worker(0)  # BUILD.md: a plain interpreter exit of gloo workers sometimes aborts
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    return _run_training(args, finetune=False)


def cmd_finetune(args: argparse.Namespace) -> int:
    return _run_training(args, finetune=True)


def cmd_eval(args: argparse.Namespace) -> int:
    from .eval.evaluator import evaluate_eigen, evaluate_kitti2015, evaluate_predictions

    _set_threads(args.threads)
    common = dict(json_path=args.json, per_image_csv=args.csv, print_table=True)
    if args.predictions is not None:
        if args.weights is not None or args.compile:
            raise CLIError("--predictions scores existing result files: do not combine it with "
                           + ("--weights" if args.weights is not None else "--compile"))
        evaluate_predictions(args.predictions, args.root, error_map_dir=args.error_maps,
                             error_map_indices=args.error_map_frames, **common)
        return 0
    model, trained = _load_model(args.weights, args.model_config, args.device)
    model = _compiled_if(model, args.compile, tuple(args.size), 2)  # both directions in one batch
    kwargs = dict(size=tuple(args.size), iters=args.iters, flip_postprocess=not args.no_flip, device=args.device,
                  flip_convention=args.flip_convention, **common)
    if args.dataset == "kitti2015":
        evaluate_kitti2015(model, args.root, error_map_dir=args.error_maps, error_map_indices=args.error_map_frames,
                           **kwargs)
    else:
        if args.split_file is None:
            raise CLIError("--dataset eigen needs --split-file (the Eigen test list, e.g. eigen_test_files.txt)")
        evaluate_eigen(model, args.root, args.split_file, **kwargs)
    if not trained:
        print("WARNING: these figures come from a randomly initialised network (no --weights).", file=sys.stderr)
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    from .eval.submission import write_submission

    _set_threads(args.threads)
    model, trained = _load_model(args.weights, args.model_config, args.device)
    if not trained:
        raise CLIError("--weights is required: a submission from a random network is meaningless")
    zip_path = args.zip if args.zip else None
    summary = write_submission(model, args.root, args.out, zip_path, size=tuple(args.size), iters=args.iters,
                               flip_postprocess=not args.no_flip, device=args.device,
                               flip_convention=args.flip_convention)
    print(f"wrote {args.out}{' and ' + str(zip_path) if zip_path else ''}: {summary}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import export_onnx

    model, _ = _load_model(args.weights, None, "cpu")
    model.eval()
    iters = model.config.iters if args.iters is None else args.iters
    try:
        path = export_onnx(model, args.onnx, size=tuple(args.size), iters=iters, opset=args.opset)
    except ModuleNotFoundError as exc:
        raise CLIError(str(exc)) from exc
    h, w = args.size
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB, opset {args.opset}): inputs image1, image2 "
          f"(B, 3, {h}, {w}) RGB in [0, 1] and K (B, 3, 3); outputs disparity, scene_flow, optical_flow of the "
          f"final iteration; fixed {h}x{w} and {iters} iterations, dynamic batch B")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import DemoConfig, demo_config, run_demo

    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(DemoConfig)
              if hasattr(args, f.name) and f.name not in ("preset", "train_overrides")}
    try:
        config = demo_config(args.preset, train_overrides=tuple(args.set or ()), **fields)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    run_demo(config)
    return 0


def _key_values(items: Optional[Sequence[str]], option: str) -> Dict[str, Any]:
    """``["a=1", "b=x"]`` -> {"a": 1, "b": "x"} (values parsed as YAML scalars)."""
    import yaml

    out: Dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CLIError(f"{option} {item!r}: expected KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


def cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    from . import diagnostics
    from .io_utils import atomic_write_text
    from .model import load_config

    _set_threads(args.threads)
    try:
        indices = [int(i) for i in args.pairs.split(",") if i.strip()]
    except ValueError as exc:
        raise CLIError(f"--pairs must be comma-separated pair indices, got {args.pairs!r}") from exc
    pairs = diagnostics.load_pairs(args.root, indices)
    held_out = None
    if args.held_out:
        try:
            held_out = diagnostics.load_pairs(args.root, [int(i) for i in args.held_out.split(",") if i.strip()])
        except ValueError as exc:
            raise CLIError(f"--held-out: {exc}") from exc
    records = []

    def emit(rec):
        records.append(rec)
        print(json.dumps(rec), flush=True)

    if args.experiment == "direct":
        lr = diagnostics.DIRECT_LR if args.lr is None else args.lr
        emit(diagnostics.direct_optimisation(pairs, steps=args.steps, lr=lr, **_key_values(args.set, "--set")))
    else:
        fields = {"iters": args.iters, **_key_values(args.set_model, "--set-model")}
        model = diagnostics.config_with(load_config(args.model), **fields)
        lr = diagnostics.OVERFIT_LR if args.lr is None else args.lr
        diagnostics.overfit(pairs, model, mode=args.mode, steps=args.steps, lr=lr, grad_clip=args.grad_clip,
                            loss_kwargs=_key_values(args.set, "--set"), eval_every=args.eval_every, seed=args.seed,
                            callback=emit, batch_size=args.batch_size, held_out=held_out)
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(records, indent=2) + "\n")
    return 0


# ---- parser ------------------------------------------------------------------------------------
def _add_flip_convention(p: argparse.ArgumentParser) -> None:
    from .geometry import FLIP_CONVENTIONS

    p.add_argument("--flip-convention", choices=FLIP_CONVENTIONS, default="pixel",
                   help="principal point of the flipped pass of the flip post-processing: W-1-c_x "
                        "(pixel, the exact mirror; default) or W-c_x (release, the authors' code)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raft-msf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("infer", help="depth, optical flow and scene flow for an image pair or a sequence folder")
    p.add_argument("inputs", nargs="+", help="IMG1 IMG2, or one folder of consecutive frames")
    p.add_argument("--weights", help="weights directory or .safetensors file (default: random init, with a warning)")
    p.add_argument("--model-config", help="model YAML for a random init (default: the RAFT-MSF configuration)")
    p.add_argument("--calib", help="KITTI calib_cam_to_cam.txt (K from P_rect_02)")
    for name in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{name}", type=float, help=f"intrinsics {name} in pixels of the input image")
    p.add_argument("--out", default="infer_out", help="output folder (default: infer_out)")
    p.add_argument("--size", type=int, nargs=2, default=(256, 832), metavar=("H", "W"), help="network input size")
    p.add_argument("--flip-pp", action="store_true", help="flip post-processing (2x the time)")
    _add_flip_convention(p)
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model: the first pair compiles (about 1-2 min on 2 CPU cores), "
                        "later pairs of the same size run faster; for sequence folders")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.set_defaults(func=cmd_infer)

    from .data.synthetic import SyntheticConfig

    p = sub.add_parser("make-synthetic", help="render KITTI-format raw and Scene Flow 2015 folders with exact GT")
    p.add_argument("--out", required=True, help="output folder")
    add_dataclass_arguments(p, SyntheticConfig)
    p.set_defaults(func=cmd_make_synthetic)

    for name, func, what in (("train", cmd_train, "self-supervised training on KITTI raw (stereo video)"),
                             ("finetune", cmd_finetune, "semi-supervised fine-tuning with KITTI 2015 GT + raw pairs")):
        p = sub.add_parser(name, help=what)
        p.add_argument("--config", help="training YAML (a path, or a name in raft_msf/configs such as train_small_cpu.yaml)")
        p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in output_dir")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. total_steps=100 optim.lr=2e-4")
        p.set_defaults(func=func)

    p = sub.add_parser("eval", help="KITTI Scene Flow 2015 / Eigen depth evaluation, or scoring of result files")
    p.add_argument("--dataset", choices=("kitti2015", "eigen"), default="kitti2015", help="(default: kitti2015)")
    p.add_argument("--root", required=True, help="dataset root (KITTI 2015 GT root, or the KITTI raw root for eigen)")
    p.add_argument("--weights", help="weights directory or .safetensors file")
    p.add_argument("--model-config", help="model YAML for a random init (a smoke test only)")
    p.add_argument("--predictions", help="score a folder of KITTI-format results (disp_0/, disp_1/, flow/) instead")
    p.add_argument("--split-file", help="Eigen test list (eigen only)")
    p.add_argument("--size", type=int, nargs=2, default=(256, 832), metavar=("H", "W"), help="network input size")
    p.add_argument("--iters", type=int, help="recurrent iterations (default: the model's)")
    p.add_argument("--no-flip", action="store_true", help="no flip post-processing")
    _add_flip_convention(p)
    p.add_argument("--json", help="write the figures to this JSON file")
    p.add_argument("--csv", help="write per-image figures to this CSV file")
    p.add_argument("--error-maps", help="folder for KITTI-style error maps")
    p.add_argument("--error-map-frames", type=int, nargs="*", default=(), help="frame indices for --error-maps")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model: the first image compiles (about 1-2 min on 2 CPU cores), the rest run faster")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("submit", help="write the KITTI scene flow benchmark folders (disp_0, disp_1, flow) and a zip")
    p.add_argument("--root", required=True, help="KITTI 2015 root holding testing/")
    p.add_argument("--weights", required=True, help="weights directory or .safetensors file")
    p.add_argument("--model-config", help=argparse.SUPPRESS)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--zip", help="also write this zip file")
    p.add_argument("--size", type=int, nargs=2, default=(256, 832), metavar=("H", "W"), help="network input size")
    p.add_argument("--iters", type=int, help="recurrent iterations (default: the model's)")
    p.add_argument("--no-flip", action="store_true", help="no flip post-processing")
    _add_flip_convention(p)
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.set_defaults(func=cmd_submit)

    from .export import DEFAULT_OPSET, DEFAULT_SIZE, MAX_OPSET, MIN_OPSET

    p = sub.add_parser("export", help="write the network as an ONNX graph of standard operators "
                                      "(ONNX Runtime, OpenVINO, ...)")
    p.add_argument("--weights", required=True, help="weights directory or .safetensors file")
    p.add_argument("--onnx", required=True, help="the .onnx file to write")
    p.add_argument("--size", type=int, nargs=2, default=DEFAULT_SIZE, metavar=("H", "W"),
                   help=f"network input size, fixed in the graph (default: {DEFAULT_SIZE[0]} {DEFAULT_SIZE[1]})")
    p.add_argument("--iters", type=int, help="recurrent iterations, unrolled into the graph (default: the model's)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                   help=f"ONNX opset, {MIN_OPSET} to {MAX_OPSET} (default: {DEFAULT_OPSET})")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("diagnose", help="flow-learning experiments on labelled pairs (direct optimisation, overfitting)")
    p.add_argument("experiment", choices=("direct", "overfit"),
                   help="direct: optimise a free scene-flow field; overfit: train a network on the pairs")
    p.add_argument("--root", required=True, help="KITTI Scene Flow 2015 folder with GT (e.g. <synthetic>/kitti2015)")
    p.add_argument("--pairs", default="0", help="comma-separated pair indices (default: 0)")
    p.add_argument("--steps", type=int, default=90, help="optimisation steps (default: 90)")
    p.add_argument("--lr", type=float, help="learning rate (default: 0.05 direct, 2e-4 overfit)")
    p.add_argument("--mode", choices=("selfsup", "supervised"), default="selfsup", help="overfit loss (default: selfsup)")
    p.add_argument("--model", default="small", help="overfit: model preset or YAML (default: small)")
    p.add_argument("--iters", type=int, default=4, help="overfit: GRU iterations (default: 4)")
    p.add_argument("--grad-clip", type=float, default=1.0, help="overfit: gradient-norm clip, 0 = none (default: 1)")
    p.add_argument("--eval-every", type=int, default=30, help="overfit: score every N steps (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="overfit: initialisation seed (default: 0)")
    p.add_argument("--batch-size", type=int, help="overfit: pairs per step, taken in turn (default: all)")
    p.add_argument("--held-out", help="overfit: comma-separated pairs also scored, never trained on")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="loss argument (overfit: SelfSupSceneFlowLoss / SemiSupFinetuneLoss; direct: smooth_weight, "
                        "ssim_weight, photometric), repeatable")
    p.add_argument("--set-model", action="append", metavar="KEY=VALUE", help="overfit: model config field, repeatable")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--json", help="also write all records to this JSON file")
    p.set_defaults(func=cmd_diagnose)

    from .demo import DEMO_PRESETS, DemoConfig

    p = sub.add_parser("demo", help="synthetic data -> self-supervised training -> KITTI-metric report (the main job)")
    p.add_argument("--preset", choices=sorted(DEMO_PRESETS), default="default",
                   help="starting values of the options below ('long': about half an hour on 2 cores); "
                        "options given explicitly win")
    add_dataclass_arguments(p, DemoConfig, skip=("preset", "train_overrides"), omit_unset=True)
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="training-config override after the demo's recipe, repeatable "
                        "(e.g. --set loss.sf_smooth_weight=200 --set model.mask_init=default)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # An application owns its process: keep freed memory for the next call of the same size
    # (raft_msf.ops.memory: 3-12 % of an inference call's time on the AMD EPYC Zen 5).
    from .ops import memory

    memory.keep_freed_memory()
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        print(f"raft-msf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as exc:
        print(f"raft-msf {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
