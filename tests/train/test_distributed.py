"""2-process gloo training on CPU equals 1 process that accumulates the same two half-batches.

The context encoder's BatchNorm computes statistics per process, so DDP with 2 x batch b is
*not* one process with batch 2b; it is one process with batch b and 2 accumulation steps over
the same two halves (StepBatchSampler gives rank r of a W-process run chunk r of the global
batch, and micro-batch a of an accumulating run chunk a). We compare the summed gradients.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from raft_msf.train import Trainer, load_checkpoint, load_train_config
from raft_msf.train.distributed import StepBatchSampler, init_distributed

from .conftest import tiny_overrides

REPO = Path(__file__).resolve().parents[2]


class _GradRecorder(Trainer):
    def on_gradients(self, step, model):
        self.grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _worker(rank, world, init_file, overrides, out_dir):
    torch.set_num_threads(1)
    info = init_distributed("cpu", init_method=f"file://{init_file}", rank=rank, world_size=world)
    cfg = load_train_config(None, overrides)
    trainer = _GradRecorder(cfg, dist_info=info)
    trainer.fit()
    torch.save(trainer.grads, Path(out_dir) / f"grads_rank{rank}.pt")
    from raft_msf.train.distributed import exit_worker

    exit_worker(0)


def test_sampler_layout_matches_accumulation():
    one = StepBatchSampler(16, 2, seed=3, total_steps=5, accum_steps=2)
    ranks = [StepBatchSampler(16, 2, seed=3, total_steps=5, rank=r, world_size=2) for r in range(2)]
    for step in range(5):
        for a in range(2):
            assert one.step_indices(step, a) == ranks[a].step_indices(step, 0)
    resumed = list(StepBatchSampler(16, 2, seed=3, total_steps=5, start_step=3, accum_steps=2))
    assert resumed == list(one)[3 * 2:]


@pytest.mark.slow
def test_two_process_gloo_matches_single_process_accumulation(synthetic_root, tmp_path):
    ov = dict(total_steps=1, checkpoint_every=0, batch_size=1)
    single_cfg = load_train_config(None, tiny_overrides(synthetic_root, tmp_path / "single", grad_accum_steps=2, **ov))
    threads = torch.get_num_threads()
    try:
        single = _GradRecorder(single_cfg)
        single.fit()
    finally:
        torch.set_num_threads(threads)
    ddp_overrides = tiny_overrides(synthetic_root, tmp_path / "ddp", **ov)
    torch.multiprocessing.spawn(_worker, args=(2, str(tmp_path / "pg"), ddp_overrides, str(tmp_path)), nprocs=2, join=True)
    g0 = torch.load(tmp_path / "grads_rank0.pt", weights_only=True)
    g1 = torch.load(tmp_path / "grads_rank1.pt", weights_only=True)
    assert g0.keys() == single.grads.keys() == g1.keys()
    for name, ref in single.grads.items():
        assert torch.equal(g0[name], g1[name]), name  # all-reduced: identical on both ranks
        torch.testing.assert_close(g0[name], ref, rtol=1e-4, atol=1e-6, msg=name)
    # rank 0 alone wrote the outputs; the final step's checkpoint holds the same parameters on both paths
    assert (tmp_path / "ddp" / "checkpoints" / "step_00000001.pt").is_file()
    a = load_checkpoint(tmp_path / "ddp" / "checkpoints")["model"]
    b = load_checkpoint(tmp_path / "single" / "checkpoints")["model"]
    for k in a:
        if a[k].is_floating_point() and "running" not in k:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=2e-6, msg=k)


@pytest.mark.slow
def test_torchrun_cli_two_processes(synthetic_root, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.is_file():
        pytest.skip("torchrun not installed next to the interpreter")
    out = tmp_path / "trun"
    cmd = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "raft_msf.train",
           *tiny_overrides(synthetic_root, out, total_steps=2, checkpoint_every=1, batch_size=1)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert load_checkpoint(out / "checkpoints")["step"] == 2
    assert (out / "train_log.jsonl").read_text().count('"kind": "train"') == 2  # one writer
