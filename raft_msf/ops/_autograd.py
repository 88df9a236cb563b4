"""Autograd registration shared by the op modules: the backward ops are first order only.

Every ``_<op>_backward`` is registered with an autograd formula that raises, so a double
backward (``create_graph=True``, then differentiating the gradients) fails with a clear error
instead of torch's "no autograd kernel" warning and a silent zero.
"""

from __future__ import annotations

import torch

__all__ = ["register_first_order_only"]


def register_first_order_only(name: str, public: str) -> None:
    """Register ``raft_msf::<name>`` (the backward of ``public``) as not differentiable."""

    def backward(ctx, *grads):
        raise RuntimeError(
            f"raft_msf::{name} is not differentiable: double backward of {public} (create_graph=True, then "
            f"differentiating the gradients) is not supported"
        )

    torch.library.register_autograd(f"raft_msf::{name}", backward, setup_context=lambda ctx, inputs, output: None)
