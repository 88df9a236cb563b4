"""RAFTMSF is a plain nn.Module: every call runs its own modules on its current parameters.

One test per way a PyTorch user changes a model behind a module's back (issue 27's table).
Each compares the model with a fresh one built from its current ``state_dict`` (and the same
non-tensor change), so a cached derived copy that missed the change shows as a difference of
pixels. The fast formulation is the explicit snapshot (:func:`raft_msf.model.optimize`,
tests/model/test_frozen.py).
"""

import pytest
import torch
from torch import nn
from torch.nn.utils import prune

from tests.model._builders import intrinsics, smooth_pair, tiny_model

H, W = 32, 64
#: Two runs of the same computation on the same weights agree to the last bits; this bounds
#: nothing but float reassociation across calls.
SAME = dict(rtol=0.0, atol=1e-5)


@pytest.fixture
def pair():
    img1, img2 = smooth_pair(2, H, W)
    return img1, img2, intrinsics(2, H, W)


def _run(model, pair, **kw):
    with torch.no_grad():
        out = model(*pair, **kw)
    return torch.cat([out.disp[-1], out.sf[-1], out.flow[-1]], dim=1)


def _fresh(model, **overrides):
    """A new tiny model (another seed: other weights until loaded) with ``model``'s current state and modes."""
    twin = tiny_model(seed=99, **overrides)
    twin.load_state_dict(model.state_dict())
    for (name, a), (_, b) in zip(model.named_modules(), twin.named_modules()):
        b.training = a.training
    return twin


def _assert_same(got, want):
    torch.testing.assert_close(got, want, **SAME)


def test_fused_adam_steps_are_seen(pair):
    """Fused optimisers change the parameters without bumping their version counters."""
    model = tiny_model().eval()
    _run(model, pair)  # a first inference call (a cache, if any, is built here)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2, fused=True)
    for _ in range(2):
        opt.zero_grad()
        out = model(*pair)
        (out.disp[-1].mean() + out.sf[-1].abs().mean()).backward()
        opt.step()
    got = _run(model, pair)
    _assert_same(got, _run(_fresh(model), pair))


def test_writes_through_data_are_seen(pair):
    model, other = tiny_model().eval(), tiny_model(seed=1).eval()
    _run(model, pair)
    for p, q in zip(model.parameters(), other.parameters()):
        p.data.copy_(q.data)  # old-style weight sync / EMA
    _assert_same(_run(model, pair), _run(other, pair))


def test_a_model_built_and_loaded_under_inference_mode(pair):
    other = tiny_model(seed=1).eval()
    with torch.inference_mode():
        model = tiny_model().eval()
        _run(model, pair)
        model.load_state_dict(other.state_dict())  # in-place copies into inference tensors
        loaded = _run(model, pair)
        for p in model.parameters():
            p.mul_(1.1)
        scaled = _run(model, pair)
    _assert_same(loaded, _run(other, pair))
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(1.1)
    _assert_same(scaled, _run(other, pair))


def test_a_sub_module_in_training_mode(pair):
    model = tiny_model().eval()
    _run(model, pair)
    model.cnet.layer1.train()  # batch statistics in that layer only
    twin = _fresh(model)
    _assert_same(_run(model, pair), _run(twin, pair))


def test_a_stage_in_training_mode_sees_the_whole_batch_once(pair):
    """BatchNorm in training mode normalises over the batch and counts one step per call."""
    model = tiny_model().eval()
    model.cnet.train()
    batches = []
    model.cnet.register_forward_pre_hook(lambda m, args: batches.append(args[0].shape[0]))
    counts = [m.num_batches_tracked.clone() for m in model.cnet.modules() if isinstance(m, nn.BatchNorm2d)]
    _run(model, pair)
    assert batches == [2]
    for before, m in zip(counts, [m for m in model.cnet.modules() if isinstance(m, nn.BatchNorm2d)]):
        assert int(m.num_batches_tracked) == int(before) + 1


@pytest.mark.parametrize("change", ["activation", "batch_norm_eps"])
def test_non_tensor_changes_after_the_first_call(pair, change):
    def apply(m):
        if change == "activation":
            m.update_block.disp_head[1] = nn.Tanh()
        else:
            m.cnet.norm1.eps = 0.5

    model = tiny_model().eval()
    with torch.no_grad():  # statistics far from (0, 1), so eps matters
        model.cnet.norm1.running_var.uniform_(0.05, 0.2)
    before = _run(model, pair)
    apply(model)
    twin = _fresh(model)
    apply(twin)
    got = _run(model, pair)
    _assert_same(got, _run(twin, pair))
    assert (got - before).abs().max() > 1e-3  # the change matters


def test_forward_hooks_run_as_in_plain_pytorch(pair):
    model = tiny_model().eval()
    _run(model, pair)  # hooks registered after a first call
    calls = {"update_block.disp_head.0": 0, "cnet.norm1": 0, "fnet.conv1": 0}
    modules = dict(model.named_modules())
    for name in calls:
        modules[name].register_forward_hook(lambda m, args, out, name=name: calls.__setitem__(name, calls[name] + 1))
    _run(model, pair)
    iters = model.config.iters
    # one call per iteration; the context encoder once; fnet once on [img1, img2]
    assert calls == {"update_block.disp_head.0": iters, "cnet.norm1": 1, "fnet.conv1": 1}


def test_a_hook_that_changes_an_output_is_applied(pair):
    model = tiny_model().eval()
    _run(model, pair)  # a hook registered after a first call
    model.update_block.sf_head.register_forward_hook(lambda m, args, out: out * 0)
    with torch.no_grad():
        out = model(*pair)
    assert all(float(sf.abs().max()) == 0.0 for sf in out.sf)  # no scene-flow update ever lands


def test_pruned_convolutions(pair):
    model = tiny_model().eval()
    _run(model, pair)
    conv = model.update_block.disp_head[0]
    prune.l1_unstructured(conv, "weight", amount=0.5)
    got = _run(model, pair)
    twin = tiny_model().eval()
    twin.load_state_dict({k: v for k, v in model.state_dict().items() if "disp_head.0.weight" not in k}, strict=False)
    with torch.no_grad():
        twin.update_block.disp_head[0].weight.copy_(conv.weight)
    _assert_same(got, _run(twin, pair))
    assert (got - _run(tiny_model().eval(), pair)).abs().max() > 1e-4


def test_the_package_keeps_no_cache_keyed_on_version_counters():
    """No module or stage copy is cached on (data_ptr, _version): the plain model has nothing to go stale."""
    from pathlib import Path

    import raft_msf

    root = Path(raft_msf.__file__).parent
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py") if "._version" in p.read_text()]
    assert offenders == []
