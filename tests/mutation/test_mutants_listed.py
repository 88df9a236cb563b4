"""The mutant list of tests/mutation/mutate.py parses, and every mutant still applies to the code.

A failure here lists the stale mutants: the code changed under their snippets. Refresh each
``original`` (and ``replacement``) in tests/mutation/mutants.yaml, then run
``python tests/mutation/mutate.py --files <the changed files>``.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("raft_msf_mutate", Path(__file__).with_name("mutate.py"))
mutate = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = mutate  # dataclasses look their module up there
_spec.loader.exec_module(mutate)

#: The mutant list covers at least these files (issue 30).
COVERED = ("raft_msf/model/raft_msf.py", "raft_msf/inference.py", "raft_msf/weights.py", "raft_msf/train/checkpoint.py",
           "raft_msf/eval/metrics.py")


def test_the_list_parses_and_covers_the_files():
    mutants = mutate.load_mutants()
    assert len(mutants) >= 25
    files = {m.file for m in mutants}
    assert set(COVERED) <= files and any(f.startswith("raft_msf/losses/") for f in files)
    for m in mutants:
        assert (REPO / m.file).is_file(), f"{m.id}: no file {m.file}"
        for test in m.tests:
            assert (REPO / test.split("::")[0]).is_file(), f"{m.id}: no test file {test}"


def test_every_mutant_applies_once_and_parses():
    stale, broken = [], []
    for m in mutate.load_mutants():
        source = (REPO / m.file).read_text()
        mutated = mutate.apply(source, m)
        if mutated is None:
            stale.append(f"{m.id} ({m.file}: the snippet occurs {source.count(m.original)} times)")
        elif m.file.endswith(".py") and not mutate.parses(mutated, m.file):
            broken.append(m.id)
    assert not stale, "stale mutants, refresh them in tests/mutation/mutants.yaml:\n  " + "\n  ".join(stale)
    assert not broken, f"mutants that do not parse: {broken}"


def test_apply_and_the_list_checks(tmp_path):
    m = mutate.Mutant("x", "f.py", "a = 1", "a = 2", ("t.py",))
    assert mutate.apply("a = 1\nb = 1\n", m) == "a = 2\nb = 1\n"
    assert mutate.apply("a = 1\na = 1\n", m) is None and mutate.apply("b = 1\n", m) is None
    assert mutate.parses("a = (1,\n", "f.py") is False
    bad = tmp_path / "m.yaml"
    bad.write_text("mutants:\n  - id: x\n    file: f.py\n    original: a\n    replacement: a\n    tests: [t.py]\n")
    with pytest.raises(ValueError, match="replacement equals the original"):
        mutate.load_mutants(bad)
    bad.write_text("mutants:\n  - id: x\n    file: f.py\n    original: a\n    tests: [t.py]\n")
    with pytest.raises(ValueError, match=r"missing \['replacement'\]"):
        mutate.load_mutants(bad)
    assert ast.parse(Path(mutate.__file__).read_text())  # the runner itself
