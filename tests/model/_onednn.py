"""oneDNN's verbose log in tests: which weights a call reorders (a packed weight in the layout its
convolution takes is never reordered again)."""

import re

import torch

_SRC_FORMAT = re.compile(r"src:\w+::blocked:(\w+)")


def weight_reorders(verbose_output: str) -> list:
    """oneDNN's reorders of packed (blocked) weights in ``ONEDNN_VERBOSE`` output: the src format of
    a packed weight has digits (``Acdb48a``); a dense weight's is plain letters (``abcd``, ``acdb``)."""
    found = []
    for line in verbose_output.splitlines():
        src = _SRC_FORMAT.search(line) if ",exec,cpu,reorder," in line else None
        if src is not None and any(ch.isdigit() for ch in src.group(1)):
            found.append(line)
    return found


def all_reorders(verbose_output: str) -> list:
    """Every reorder oneDNN ran in ``ONEDNN_VERBOSE`` output (of weights dense or packed, or of maps)."""
    return [line for line in verbose_output.splitlines() if ",exec,cpu,reorder," in line]


def run_verbose(capfd, fn):
    """fn() with oneDNN's verbose output on; that output (oneDNN prints to the process's stdout)."""
    capfd.readouterr()
    with torch.no_grad(), torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
        out = fn()
    return out, capfd.readouterr().out
