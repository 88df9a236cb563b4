"""The training loop: loss goes down, bit-for-bit resume, resume after SIGKILL, logging, errors."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

from raft_msf.train import ConfigError, Trainer, load_checkpoint, load_train_config, train
from raft_msf.train.checkpoint import checkpoint_name, latest_checkpoint, list_checkpoints

from .conftest import HEIGHT, WIDTH, tiny_overrides

REPO = Path(__file__).resolve().parents[2]


def _params(path):
    return load_checkpoint(path)["model"]


def test_short_run_lowers_the_loss(synthetic_root, tmp_path):
    # overfit a fixed pair of samples: no augmentation, no flips, one batch of 2 repeated
    cfg = load_train_config(None, tiny_overrides(
        synthetic_root, tmp_path / "run", total_steps=16, checkpoint_every=0, log_every=4,
        augmentation__enabled="false", data__flip_prob=0.0,
        data__split_file=_two_pair_split(synthetic_root, tmp_path)))
    result = train(cfg)
    losses = [v for _, v in result.loss_history]
    assert result.final_step == 16 and len(losses) == 16
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.7 * first, losses
    records = [json.loads(l) for l in result.log_path.read_text().splitlines()]
    assert [r["step"] for r in records] == [4, 8, 12, 16] and all(r["kind"] == "train" for r in records)
    assert {"loss", "lr", "disp", "sf", "grad_norm", "step_time_s"} <= set(records[0])
    assert (result.weights_path / "model.safetensors").is_file()
    assert result.last_checkpoint is not None and load_checkpoint(result.last_checkpoint)["step"] == 16


def _two_pair_split(root: Path, tmp_path: Path) -> Path:
    lines = (root / "raw" / "train_files.txt").read_text().splitlines()[:2]
    path = tmp_path / "two_pairs.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_resume_is_bit_for_bit(synthetic_root, tmp_path):
    threads = torch.get_num_threads()
    try:
        # 8 pairs / global batch 2 = 4 steps per epoch: 6 steps cross an epoch boundary; with augmentation and flips
        common = dict(total_steps=6, checkpoint_every=3, grad_accum_steps=2, batch_size=1)
        full = train(load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "full", **common)))
        part_cfg = load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "part", **common))
        part_cfg.total_steps = 3  # stop after the first checkpoint
        first = train(part_cfg)
        assert first.final_step == 3
        resumed = train(load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "part", **common)), resume=True)
    finally:
        torch.set_num_threads(threads)
    assert resumed.start_step == 3 and resumed.final_step == 6
    assert full.loss_history[3:] == resumed.loss_history  # the same batches, the same losses
    a, b = _params(full.last_checkpoint), _params(resumed.last_checkpoint)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa, sb = load_checkpoint(full.last_checkpoint), load_checkpoint(resumed.last_checkpoint)
    for ga, gb in zip(sa["optimizer"]["state"].values(), sb["optimizer"]["state"].values()):
        assert torch.equal(ga["exp_avg"], gb["exp_avg"]) and torch.equal(ga["exp_avg_sq"], gb["exp_avg_sq"])
    # the resumed log continues the first one without duplicates
    steps = [json.loads(l)["step"] for l in resumed.log_path.read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]


def _run_cli(args, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "raft_msf.train", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_resume_after_sigkill(synthetic_root, tmp_path):
    out = tmp_path / "killed"
    ov = tiny_overrides(synthetic_root, out, total_steps=400, checkpoint_every=1, keep_checkpoints=0)
    proc = _run_cli(ov)
    ckdir = out / "checkpoints"
    deadline = time.time() + 90
    try:
        while time.time() < deadline and proc.poll() is None:
            if len(list_checkpoints(ckdir)) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stdout.read()
        assert list_checkpoints(ckdir), "no checkpoint appeared in 90 s"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # every file a killed writer left behind is either absent or complete
    saved = list_checkpoints(ckdir)
    for p in saved:
        load_checkpoint(p)
    # The resume point is the checkpoint `latest` names: one step behind the newest file when the
    # kill fell between a checkpoint's rename and the pointer's update.
    k = load_checkpoint(latest_checkpoint(ckdir))["step"]
    assert k >= max(load_checkpoint(p)["step"] for p in saved) - 1
    target = k + 2
    resumed = _run_cli([*ov, f"total_steps={target}", "--resume"])
    text, _ = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, text
    assert f"at step {k}" in text and f"done: step {target}" in text, text
    steps = [load_checkpoint(p)["step"] for p in list_checkpoints(ckdir)]  # all load: none torn
    assert max(steps) == target and set(range(k + 1, target + 1)) <= set(steps)
    _assert_continues_the_optimizer(load_checkpoint(ckdir / checkpoint_name(k)),
                                    load_checkpoint(ckdir / checkpoint_name(k + 1)))


def _assert_continues_the_optimizer(before, after):
    """``after`` (one step past ``before``) was made by an optimizer and scheduler that resumed from
    ``before``'s states, not fresh ones: Adam's step count went on, exp_avg_sq decayed from
    before's (v' = beta2 v + (1 - beta2) g^2 >= beta2 v elementwise, exactly in float: the product
    is the one Adam rounds, the added term is >= 0), and the schedule's step count went on."""
    k = before["step"]
    sa, sb = before["optimizer"]["state"], after["optimizer"]["state"]
    assert sa.keys() == sb.keys() and sa
    beta2 = after["optimizer"]["param_groups"][0]["betas"][1]
    for i in sa:
        assert float(sa[i]["step"]) == k and float(sb[i]["step"]) == k + 1, (i, sa[i]["step"], sb[i]["step"])
        v0, v1 = sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]
        assert bool((v1 >= v0 * beta2).all()), f"parameter {i}: exp_avg_sq restarted instead of continuing"
    assert after["scheduler"]["last_epoch"] == before["scheduler"]["last_epoch"] + 1 == k + 1


# A child training process that SIGKILLs itself at one chosen moment: inside the torch.save of a
# checkpoint (a partial temporary file on disk), between a checkpoint's rename and its "latest"
# pointer, or in the middle of an optimizer step. Only this test's child is patched.
_KILLING_CHILD = r"""
import os, signal, sys
import torch
from raft_msf.train import checkpoint as ck
where, at = sys.argv[1], int(sys.argv[2])
def die():
    os.kill(os.getpid(), signal.SIGKILL)
if where == "torch.save":
    real_save = torch.save
    def save(obj, f, *a, **k):
        if isinstance(obj, dict) and obj.get("step") == at:
            with open(f, "wb") as h:
                h.write(b"PK\x03\x04 torn")
                h.flush()
            die()
        return real_save(obj, f, *a, **k)
    ck.torch.save = save
elif where == "latest":
    real_write = ck.atomic_write_text
    def write(path, text, *a, **k):
        if text.strip() == ck.checkpoint_name(at):
            die()
        return real_write(path, text, *a, **k)
    ck.atomic_write_text = write
elif where == "step":
    real_step = torch.optim.Adam.step
    calls = {"n": 0}
    def step(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == at:
            die()
        return real_step(self, *a, **k)
    torch.optim.Adam.step = step
from raft_msf.train.__main__ import main
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.slow
def test_sigkill_at_any_moment_then_resume_is_bit_exact(synthetic_root, tmp_path, num_threads):
    """kill -9 during a step, during a checkpoint write, or between a checkpoint and its pointer, then
    --resume: the final weights are those of the uninterrupted run, bit for bit (issue 10, item 13)."""
    common = dict(total_steps=8, checkpoint_every=2, keep_checkpoints=2, optim__milestones="[4]", num_threads=2)
    full = train(load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "full", **common)))
    expected = _params(full.last_checkpoint)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for where, at in (("torch.save", 4), ("latest", 4), ("step", 5), ("torch.save", 6)):
        out = tmp_path / f"killed_{where}_{at}"
        ov = tiny_overrides(synthetic_root, out, **common)
        child = subprocess.run([sys.executable, "-c", _KILLING_CHILD, where, str(at), *ov], cwd=REPO, env=env,
                               capture_output=True, text=True, timeout=300)
        assert child.returncode == -signal.SIGKILL, child.stdout + child.stderr
        resumed = _run_cli([*ov, "--resume"])
        text, _ = resumed.communicate(timeout=300)
        assert resumed.returncode == 0, text
        steps = [load_checkpoint(p)["step"] for p in list_checkpoints(out / "checkpoints")]
        assert max(steps) == 8, (where, at, steps)
        got = _params(out / "checkpoints")
        for k in expected:
            assert torch.equal(got[k], expected[k]), (where, at, k)


def test_validation_and_tensorboard_fallback(synthetic_root, tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError("No module named 'tensorboard'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    split = synthetic_root / "raw" / "train_files.txt"
    cfg = load_train_config(None, tiny_overrides(
        synthetic_root, tmp_path / "val", total_steps=2, val_every=2, data__val_split_file=split,
        data__val_max_batches=2, tensorboard="true"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = train(cfg)
    tb_warnings = [w for w in caught if "TensorBoard" in str(w.message)]
    assert len(tb_warnings) == 1 and "not installed" in str(tb_warnings[0].message)
    assert len(result.val_history) == 1 and result.val_history[0][0] == 2
    records = [json.loads(l) for l in result.log_path.read_text().splitlines()]
    val = [r for r in records if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["total"] > 0


def _tensorboard_run(synthetic_root, out):
    """Two logged steps with images and a validation at step 2; returns (result, the JSON log's records)."""
    split = synthetic_root / "raw" / "train_files.txt"
    cfg = load_train_config(None, tiny_overrides(synthetic_root, out, total_steps=2, tensorboard="true", image_every=1,
                                                 val_every=2, data__val_split_file=split, data__val_max_batches=1))
    result = train(cfg)
    return result, [json.loads(l) for l in result.log_path.read_text().splitlines()]


def _expected_scalars(records, result):
    """{(tag, step): value} that the trainer promises TensorBoard: each JSON train record's values as
    train/<field> (all but kind, step, time) and each validation record's terms as val/<term>."""
    expected = {}
    for r in records:
        skip = ("kind", "step", "time") if r["kind"] == "train" else ("kind", "step", "epoch", "time")
        for k, v in r.items():
            if k not in skip:
                expected[(f"{r['kind']}/{k}", r["step"])] = v
    assert [(step, expected[("val/total", step)]) for step, _ in result.val_history] == result.val_history
    return expected


class _RecordingSummaryWriter:
    """Stands in for torch.utils.tensorboard.SummaryWriter: records every call."""

    instances: list = []

    def __init__(self, log_dir=None, **kwargs):
        self.log_dir, self.scalars, self.images, self.closed = log_dir, {}, [], False
        _RecordingSummaryWriter.instances.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars[(tag, int(step))] = float(value)

    def add_image(self, tag, image, step):
        self.images.append((tag, int(step), tuple(image.shape), image.dtype, float(image.min()), float(image.max())))

    def flush(self):
        pass

    def close(self):
        self.closed = True


def test_tensorboard_logging_calls_match_the_json_log(synthetic_root, tmp_path, monkeypatch):
    """The logging path, whether or not the tensorboard package is installed: a recording
    SummaryWriter gets each JSON record's values under train/<field> and val/<term> at its step,
    the two pictures of every step (C x H x W in [0, 1]), and is closed."""
    import types

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = _RecordingSummaryWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    monkeypatch.setattr(_RecordingSummaryWriter, "instances", [])
    result, records = _tensorboard_run(synthetic_root, tmp_path / "tb")
    (writer,) = _RecordingSummaryWriter.instances
    assert Path(writer.log_dir) == tmp_path / "tb" / "tensorboard" and writer.closed
    expected = _expected_scalars(records, result)
    assert [(r["kind"], r["step"]) for r in records] == [("train", 1), ("train", 2), ("val", 2)]
    assert writer.scalars.keys() == expected.keys()
    for key, value in expected.items():
        assert writer.scalars[key] == pytest.approx(value, rel=1e-6), key
    shapes = {(tag, step): (shape, dtype, lo, hi) for tag, step, shape, dtype, lo, hi in writer.images}
    assert sorted(shapes) == [("train/disp", 1), ("train/disp", 2), ("train/l1", 1), ("train/l1", 2)]
    for (tag, _), (shape, dtype, lo, hi) in shapes.items():
        assert shape[1:] == (HEIGHT, WIDTH) and shape[0] in (1, 3) and dtype == torch.float32, tag
        assert 0.0 <= lo and hi <= 1.0 and hi > lo, tag


def test_tensorboard_writes_events_when_installed(synthetic_root, tmp_path):
    """The real writer (when the tensorboard package is installed): the event file, read back with
    tensorboard's EventAccumulator, holds the same scalars and the pictures."""
    pytest.importorskip("tensorboard", reason="the tensorboard package is not installed (pip install tensorboard); "
                        "test_tensorboard_logging_calls_match_the_json_log covers the logging calls without it")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    result, records = _tensorboard_run(synthetic_root, tmp_path / "tb")
    (events,) = (tmp_path / "tb" / "tensorboard").glob("events.out.tfevents.*")
    acc = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    got = {(tag, e.step): e.value for tag in acc.Tags()["scalars"] for e in acc.Scalars(tag)}
    expected = _expected_scalars(records, result)
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-6), key  # stored as float32
    assert sorted(acc.Tags()["images"]) == ["train/disp", "train/l1"]
    for tag in ("train/disp", "train/l1"):
        images = acc.Images(tag)
        assert [e.step for e in images] == [1, 2] and all((e.width, e.height) == (WIDTH, HEIGHT) for e in images)


def test_disparity_only_steps_keep_the_scene_flow_head_out_of_training(synthetic_root, tmp_path):
    def sf_heads(name, disparity_only_steps):
        cfg = load_train_config(None, tiny_overrides(synthetic_root, tmp_path / name, total_steps=2, checkpoint_every=1,
                                                     keep_checkpoints=0, disparity_only_steps=disparity_only_steps))
        train(cfg)
        return [{k: v for k, v in _params(p).items() if k.startswith("update_block.sf_head.")}
                for p in list_checkpoints(Path(cfg.output_dir) / "checkpoints")]

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    initial = sf_heads("frozen", 2)[-1]  # L_D only throughout: the sf head keeps its initial weights
    phased = sf_heads("phased", 1)
    plain = sf_heads("plain", 0)
    assert initial and len(phased) == len(plain) == 2
    assert same(phased[0], initial) and not same(phased[1], initial)
    assert not same(plain[0], initial)
    with pytest.raises(ConfigError, match="disparity_only_steps must be >= 0"):
        load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "bad", disparity_only_steps=-1))


def test_bf16_step_on_cpu(synthetic_root, tmp_path):
    """mixed_precision=bf16 on the CPU: the convolutions of the training step compute in bfloat16
    (CPU autocast; seen by a global forward hook), the weights stay float32, the loss is finite."""
    from torch.nn.modules.module import register_module_forward_hook

    seen = {}

    def record(module, args, output):
        if isinstance(module, torch.nn.Conv2d) and isinstance(output, torch.Tensor):
            seen[output.dtype] = seen.get(output.dtype, 0) + 1

    def run(name, precision):
        seen.clear()
        handle = register_module_forward_hook(record)
        try:
            result = train(load_train_config(None, tiny_overrides(synthetic_root, tmp_path / name, total_steps=1,
                                                                  mixed_precision=precision)))
        finally:
            handle.remove()
        return result, dict(seen)

    result, dtypes = run("bf16", "bf16")
    assert result.final_step == 1 and all(math.isfinite(v) for _, v in result.loss_history)
    assert dtypes.get(torch.bfloat16, 0) > 0 and dtypes.get(torch.bfloat16, 0) >= dtypes.get(torch.float32, 0), dtypes
    assert {v.dtype for v in _params(result.last_checkpoint).values() if v.is_floating_point()} == {torch.float32}
    _, plain = run("fp32", "none")  # the same hook sees float32 convolutions without mixed precision
    assert plain.keys() == {torch.float32}, plain


def test_fp16_on_cpu_is_a_clear_error(synthetic_root, tmp_path):
    cfg = load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "fp16", mixed_precision="fp16", device="cpu"))
    with pytest.raises(ConfigError, match="fp16 needs a CUDA device"):
        Trainer(cfg)


def test_missing_data_is_a_clear_error(tmp_path):
    cfg = load_train_config(None, [f"output_dir={tmp_path}", "progress=false", "tensorboard=false", "device=cpu"])
    with pytest.raises(ConfigError, match="data.root and data.split_file must be set"):
        train(cfg)


def test_finetune_mixed_batches(synthetic_root, tmp_path):
    from raft_msf.train import finetune

    pre = train(load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "pre", total_steps=1)))
    cfg = load_train_config(None, tiny_overrides(
        synthetic_root, tmp_path / "ft", total_steps=3, batch_size=1, checkpoint_every=2,
        finetune__kitti2015_root=synthetic_root / "kitti2015", finetune__init_weights=pre.weights_path,
        optim__lr=4e-5))
    result = finetune(cfg)
    assert result.final_step == 3
    records = [json.loads(l) for l in result.log_path.read_text().splitlines()]
    assert {"total", "unsup", "disp", "flow", "disp1", "disp2", "unsup_sf"} <= set(records[-1])
    assert all(r["disp1"] > 0 and r["flow"] > 0 for r in records)
    # 4 GT pairs, 1 per step: epoch 1 starts at step 4; resume continues
    again = finetune(load_train_config(None, tiny_overrides(
        synthetic_root, tmp_path / "ft", total_steps=5, batch_size=1, checkpoint_every=2,
        finetune__kitti2015_root=synthetic_root / "kitti2015", optim__lr=4e-5)), resume=True)
    assert again.start_step == 3 and again.final_step == 5
