import json

import pytest
import torch
from safetensors.torch import save_file

from raft_msf.model import RAFTMSF
from raft_msf.weights import (CONFIG_FILE, WEIGHTS_FILE, convert_released_checkpoint, load_weights,
                              save_weights)

from ._builders import intrinsics, smooth_pair, tiny_model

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


def _released_names(state):
    """Our default-model state dict under the release's module names (models/raft_sf.py, update.py)."""
    out = {}
    for k, v in state.items():
        r = k
        r = r.replace("disp_init_head.layers.0.", "disp_head.0.0.").replace("disp_init_head.layers.2.", "disp_head.1.0.")
        for ours, theirs in (("corr.0", "convc1"), ("corr.2", "convc2"), ("flow.0", "convf1"), ("flow.2", "convf2"),
                             ("disp.0", "convd1"), ("disp.2", "convd2"), ("sf.0", "convsf1"), ("sf.2", "convsf2")):
            r = r.replace(f"update_block.encoder.{ours}.", f"update_block.encoder.{theirs}.")
        for i in range(3):
            r = r.replace(f"update_block.disp_head.{2 * i}.", f"update_block.conv_d1.{i}.0.")
            r = r.replace(f"update_block.sf_head.{2 * i}.", f"update_block.conv_sf.{i}.0.")
        out["_model.module." + r] = v
        if ".downsample.1." in r:  # RAFT also registers the shortcut BatchNorm as norm3
            out["_model.module." + r.replace(".downsample.1.", ".norm3.")] = v
    out["_model.module.sf_head.0.0.weight"] = torch.zeros(128, 256, 3, 3)
    out["_model.module.sf_head.1.0.bias"] = torch.zeros(3)
    return out


def test_convert_released_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = RAFTMSF()
    ckpt = tmp_path / "checkpoint_best.ckpt"
    torch.save({"epoch": 1, "state_dict": _released_names(model.state_dict())}, ckpt)
    converted = convert_released_checkpoint(ckpt, out_dir=tmp_path / "converted")
    assert converted.config.first_lookup_raw_logit and not converted.config.disp_init_grad
    for k, v in model.state_dict().items():
        assert torch.equal(converted.state_dict()[k], v), k
    assert load_weights(tmp_path / "converted").config == converted.config
