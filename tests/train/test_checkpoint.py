"""Training checkpoints: weights_only payload, RNG round trip, atomic writes, torn-file errors."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from raft_msf.io_utils import atomic_write_text
from raft_msf.train import checkpoint as ck


def _parts():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [2, 4], 0.5)
    model(torch.rand(2, 3, 8, 8)).sum().backward()
    opt.step()
    sched.step()
    return model, opt, sched


def test_round_trip_weights_only(tmp_path):
    model, opt, sched = _parts()
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    gen = torch.Generator().manual_seed(5)
    path = ck.save_checkpoint(tmp_path, 7, model=model, optimizer=opt, scheduler=sched, scaler=scaler, epoch=2,
                              config={"a": 1, "b": [1, 2]}, generators={"aug": gen})
    assert path.name == "step_00000007.pt"
    assert (tmp_path / "latest").read_text().strip() == path.name
    torch.load(path, weights_only=True)  # the payload is weights_only-safe
    state = ck.load_checkpoint(tmp_path)  # a folder: its latest
    assert state["step"] == 7 and state["epoch"] == 2 and state["config"] == {"a": 1, "b": [1, 2]}
    model2, opt2, sched2 = _parts()
    model2.load_state_dict(state["model"])
    opt2.load_state_dict(state["optimizer"])
    sched2.load_state_dict(state["scheduler"])
    for a, b in zip(model.state_dict().values(), model2.state_dict().values()):
        assert torch.equal(a, b)
    assert sched2.get_last_lr() == sched.get_last_lr()


def test_rng_states_restore_exactly():
    gen = torch.Generator().manual_seed(3)
    state = ck.capture_rng_state({"aug": gen})
    draws = (random.random(), np.random.rand(3).tolist(), torch.rand(3), torch.rand(2, generator=gen))
    random.random(), np.random.rand(5), torch.rand(4), torch.rand(4, generator=gen)  # advance everything
    ck.restore_rng_state(state, {"aug": gen})
    again = (random.random(), np.random.rand(3).tolist(), torch.rand(3), torch.rand(2, generator=gen))
    assert draws[0] == again[0] and draws[1] == again[1]
    assert torch.equal(draws[2], again[2]) and torch.equal(draws[3], again[3])


def test_crash_during_write_leaves_previous_checkpoint(tmp_path, monkeypatch):
    model, opt, sched = _parts()
    first = ck.save_checkpoint(tmp_path, 1, model=model, optimizer=opt, scheduler=sched)
    real_save = torch.save

    def crashing_save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:  # half a file, then the "crash"
            fh.truncate(fh.seek(0, 2) // 2)
        raise KeyboardInterrupt("simulated crash in the middle of the write")

    monkeypatch.setattr(torch, "save", crashing_save)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(tmp_path, 2, model=model, optimizer=opt, scheduler=sched)
    monkeypatch.setattr(torch, "save", real_save)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", first.name]  # no torn file, no temp file
    assert ck.latest_checkpoint(tmp_path) == first
    assert ck.load_checkpoint(tmp_path)["step"] == 1


def test_torn_file_gives_clear_error_and_is_skipped(tmp_path):
    model, opt, sched = _parts()
    good = ck.save_checkpoint(tmp_path, 1, model=model, optimizer=opt)
    bad = ck.save_checkpoint(tmp_path, 2, model=model, optimizer=opt)
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 3])  # torn behind our back (e.g. a copy cut short)
    with pytest.raises(ck.CheckpointError, match=str(bad).replace(".", r"\.") + ".*cannot be read"):
        ck.load_checkpoint(bad)
    assert ck.latest_checkpoint(tmp_path) == good  # `latest` names a torn file: fall back to the newest good one
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ck.CheckpointError, match="junk.pt"):
        ck.load_checkpoint(tmp_path / "junk.pt")
    torch.save({"x": torch.ones(1)}, tmp_path / "other.pt")
    with pytest.raises(ck.CheckpointError, match="not a raft_msf training checkpoint"):
        ck.load_checkpoint(tmp_path / "other.pt")
    (tmp_path / "sub").mkdir()
    with pytest.raises(ck.CheckpointError, match="no training checkpoint"):
        ck.load_checkpoint(tmp_path / "sub")


def test_stale_temporaries_ignored_and_removed(tmp_path):
    model, _, _ = _parts()
    (tmp_path / ".step_00000009.pt.abc123.tmp").write_bytes(b"torn by SIGKILL")
    assert ck.list_checkpoints(tmp_path) == [] and ck.latest_checkpoint(tmp_path) is None
    ck.save_checkpoint(tmp_path, 3, model=model)
    assert not list(tmp_path.glob(".*.tmp"))


def test_keep_prunes_oldest(tmp_path):
    model, _, _ = _parts()
    for step in (1, 2, 3, 4):
        ck.save_checkpoint(tmp_path, step, model=model, keep=2)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step_00000003.pt", "step_00000004.pt"]


def test_latest_pointer_moves_only_after_its_checkpoint_is_complete(tmp_path, monkeypatch):
    """The documented order: the checkpoint file is renamed into place (complete), then `latest` is
    renamed onto its new content, so a crash between any two steps leaves a pointer that names a
    complete file. Every os.replace is intercepted: at the pointer's rename, the file it is about to
    name must already load."""
    import os

    model, opt, sched = _parts()
    ck.save_checkpoint(tmp_path, 1, model=model, optimizer=opt, scheduler=sched)
    real_replace = os.replace
    renames = []

    def spy(src, dst, *args, **kwargs):
        dst = os.fspath(dst)
        if os.path.basename(dst) == ck.LATEST_POINTER:
            named = open(src).read().strip()
            state = ck.load_checkpoint(tmp_path / named)  # complete and in place before the pointer moves
            renames.append(("latest", named, state["step"]))
        else:
            renames.append(("file", os.path.basename(dst), None))
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", spy)
    path = ck.save_checkpoint(tmp_path, 2, model=model, optimizer=opt, scheduler=sched)
    monkeypatch.setattr(os, "replace", real_replace)
    assert renames == [("file", path.name, None), ("latest", path.name, 2)], renames
    assert ck.latest_checkpoint(tmp_path, verify=False) == path


def test_prune_keeps_the_checkpoint_latest_names(tmp_path):
    """A resume from an older checkpoint points `latest` at it: pruning never deletes that file."""
    model, _, _ = _parts()
    paths = [ck.save_checkpoint(tmp_path, step, model=model) for step in (1, 2, 3)]
    atomic_write_text(tmp_path / ck.LATEST_POINTER, paths[0].name + "\n")
    removed = ck.prune_checkpoints(tmp_path, keep=1)
    assert removed == [paths[1]]
    assert ck.list_checkpoints(tmp_path) == [paths[0], paths[2]]
    assert ck.latest_checkpoint(tmp_path) == paths[0]


def test_newer_format_version_is_refused(tmp_path):
    model, _, _ = _parts()
    path = ck.save_checkpoint(tmp_path, 1, model=model)
    payload = torch.load(path, weights_only=True)
    assert payload["version"] == ck.CHECKPOINT_VERSION
    payload["version"] = ck.CHECKPOINT_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(ck.CheckpointError, match=f"format version {ck.CHECKPOINT_VERSION + 1}, newer"):
        ck.load_checkpoint(path)
