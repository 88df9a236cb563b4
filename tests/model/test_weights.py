import dataclasses
import json

import pytest
import torch
from safetensors.torch import save_file

from raft_msf.model import load_config
from raft_msf.weights import (CONFIG_FILE, WEIGHTS_FILE, convert_released_checkpoint, load_weights,
                              save_weights)

from ._builders import intrinsics, smooth_pair, tiny_model
from .release_reference import FLOW_HEAD_LEFTOVERS, RELEASE_WRAPPER_PREFIX, random_release_state, release_layout

H, W = 32, 64


def test_round_trip_same_outputs(tmp_path):
    model = tiny_model(disp_init="one_conv").eval()
    directory = save_weights(model, tmp_path / "w")
    assert (directory / WEIGHTS_FILE).is_file() and (directory / CONFIG_FILE).is_file()
    assert not [p for p in directory.iterdir() if "tmp" in p.name]
    loaded = load_weights(directory).eval()
    assert loaded.config == model.config
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    assert torch.equal(model(img1, img2, K).disp[-1], loaded(img1, img2, K).disp[-1])
    # the .safetensors file alone carries the config in its metadata
    lone = tmp_path / "lone.safetensors"
    lone.write_bytes((directory / WEIGHTS_FILE).read_bytes())
    assert load_weights(lone).config == model.config
    # overwrite in place
    save_weights(tiny_model(seed=1), directory)
    assert not torch.equal(load_weights(directory).fnet.conv1.weight, model.fnet.conv1.weight)


def test_mismatch_names_keys(tmp_path):
    directory = save_weights(tiny_model(), tmp_path / "w")
    cfg = json.loads((directory / CONFIG_FILE).read_text())
    cfg["hidden_dim"] = 20
    cfg["disp_init"] = "zero"
    (directory / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(ValueError) as err:
        load_weights(directory)
    text = str(err.value)
    assert "unexpected keys" in text and "disp_init_head.layers.0.weight" in text
    assert "shape mismatches" in text and "cnet.conv2.weight" in text


def test_missing_keys_and_no_config(tmp_path):
    model = tiny_model()
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("update_block.mask.")}
    save_file(state, str(tmp_path / "partial.safetensors"))
    (tmp_path / "partial.json").write_text(model.config.to_json())
    with pytest.raises(ValueError, match=r"missing keys: update_block\.mask\.0\.bias"):
        load_weights(tmp_path / "partial.safetensors")
    save_file(model.state_dict(), str(tmp_path / "bare.safetensors"))
    with pytest.raises(ValueError, match="no model config"):
        load_weights(tmp_path / "bare.safetensors")
    assert load_weights(tmp_path / "bare.safetensors", config=model.config).config == model.config
    with pytest.raises(FileNotFoundError):
        load_weights(tmp_path / "nothing_here")
    (tmp_path / "x.ckpt").write_bytes(b"not read")
    with pytest.raises(ValueError, match="pickled checkpoints are not loaded"):
        load_weights(tmp_path / "x.ckpt")


# Release module -> RAFTMSF module, written from the two layouts (models/raft_sf.py, update.py vs
# raft_msf/model); every other release name is ours unchanged (encoders, GRU, mask head).
_RELEASE_TO_OURS = {
    "disp_head.0.0": "disp_init_head.layers.0",
    "disp_head.1.0": "disp_init_head.layers.2",
    "update_block.encoder.convc1": "update_block.encoder.corr.0",
    "update_block.encoder.convc2": "update_block.encoder.corr.2",
    "update_block.encoder.convf1": "update_block.encoder.flow.0",
    "update_block.encoder.convf2": "update_block.encoder.flow.2",
    "update_block.encoder.convd1": "update_block.encoder.disp.0",
    "update_block.encoder.convd2": "update_block.encoder.disp.2",
    "update_block.encoder.convsf1": "update_block.encoder.sf.0",
    "update_block.encoder.convsf2": "update_block.encoder.sf.2",
    "update_block.conv_d1.0.0": "update_block.disp_head.0",
    "update_block.conv_d1.1.0": "update_block.disp_head.2",
    "update_block.conv_d1.2.0": "update_block.disp_head.4",
    "update_block.conv_sf.0.0": "update_block.sf_head.0",
    "update_block.conv_sf.1.0": "update_block.sf_head.2",
    "update_block.conv_sf.2.0": "update_block.sf_head.4",
}
#: Parameters of the released model as its evaluation log prints them (raft-msf-eval/logbook.txt).
RELEASE_PARAMETERS = 6_042_370


def _ours(release_name: str):
    """Our name of a release tensor, or None for the tensors the conversion drops."""
    if release_name.startswith(("sf_head.", "update_block.flow_head.")) or ".norm3." in release_name:
        return None
    module, field = release_name.rsplit(".", 1)
    return f"{_RELEASE_TO_OURS.get(module, module)}.{field}"


def test_release_layout_is_the_published_one():
    """The hand-written layout has the published checkpoint's 203 names and 6,042,370 parameters."""
    layout = release_layout()
    assert len(layout) == 203  # the "Restore keys" of the release's evaluation log
    params = sum(int(torch.tensor(shape).prod()) for name, shape in layout.items()
                 if name.rsplit(".", 1)[1] in ("weight", "bias") and ".downsample.1." not in name)
    assert params == RELEASE_PARAMETERS  # norm3 and downsample.1 are one module: counted once


@pytest.fixture(scope="module")
def release_state():
    return random_release_state(seed=3)


@pytest.mark.parametrize("layout", ["wrapped", "wrapped_single_process", "bare", "bare_prefixed", "with_flow_head"])
def test_convert_released_checkpoint(tmp_path, release_state, layout):
    """The release's real names, as its training saves them (wrapped) and as a bare state dict."""
    state = dict(release_state)
    if layout == "with_flow_head":  # the release's first checkpoints still had RAFT's flow_head
        state.update({k: torch.randn(shape) for k, shape in FLOW_HEAD_LEFTOVERS.items()})
    prefix = {"wrapped": RELEASE_WRAPPER_PREFIX, "wrapped_single_process": "_model.", "bare": "",
              "bare_prefixed": RELEASE_WRAPPER_PREFIX, "with_flow_head": RELEASE_WRAPPER_PREFIX}[layout]
    named = {prefix + k: v for k, v in state.items()}
    payload = named if layout.startswith("bare") else {"epoch": 62, "best_total_loss": 1.5, "state_dict": named}
    ckpt = tmp_path / "checkpoint_best.ckpt"
    torch.save(payload, ckpt)
    converted = convert_released_checkpoint(ckpt, out_dir=tmp_path / "converted")
    assert converted.config == load_config("release")
    ours = converted.state_dict()
    mapped = {}
    for name, value in state.items():
        target = _ours(name)
        if target is not None:
            mapped[target] = name
            assert torch.equal(ours[target], value), (name, target)
    assert set(mapped) == set(ours)  # every tensor of ours came from its release name
    assert load_weights(tmp_path / "converted").config == load_config("release")


def test_convert_overrides_and_errors(tmp_path, release_state):
    named = {RELEASE_WRAPPER_PREFIX + k: v for k, v in release_state.items()}
    ckpt = tmp_path / "ok.ckpt"
    torch.save({"state_dict": named}, ckpt)
    assert convert_released_checkpoint(ckpt, iters=6).config == dataclasses.replace(load_config("release"), iters=6)
    with pytest.raises(ValueError, match="unknown RAFTMSFConfig field.*itters"):
        convert_released_checkpoint(ckpt, itters=6)

    def fails(payload, match):
        path = tmp_path / "bad.ckpt"
        torch.save(payload, path)
        with pytest.raises(ValueError, match=match):
            convert_released_checkpoint(path)

    missing = dict(named)
    del missing[RELEASE_WRAPPER_PREFIX + "update_block.mask.2.bias"]
    fails({"state_dict": missing}, r"1 missing keys: update_block\.mask\.2\.bias")
    extra = {**named, RELEASE_WRAPPER_PREFIX + "update_block.conv_x.0.0.weight": torch.zeros(1)}
    fails({"state_dict": extra}, r"1 unexpected keys: update_block\.conv_x\.0\.0\.weight")
    wrong = {**named, RELEASE_WRAPPER_PREFIX + "update_block.mask.2.bias": torch.zeros(9)}
    fails({"state_dict": wrong}, r"shape mismatches: update_block\.mask\.2\.bias: file \(9,\) vs model \(576,\)")
    fails({"epoch": 3, "optimizer": {}}, "neither the release's checkpoint.*non-tensor entries: epoch, optimizer")
    fails({}, "neither the release's checkpoint.*empty")
    fails([1, 2], "expected the release's checkpoint.*got a list")
    fails({"state_dict": [1]}, "'state_dict' holds a list")
    fails({"state_dict": {**named, "_model.module.note": "x"}}, "entry '_model.module.note' is a str")
