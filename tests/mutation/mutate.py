"""Mutation testing of raft_msf: plant listed one-line bugs, one at a time, and run the tests meant to catch them.

Each mutant of tests/mutation/mutants.yaml names a file, an exact snippet of it, its replacement
and the tests to run. The script copies the repository (package, tests, benchmarks; never the
virtual environment, the build or .git) to a temporary folder, so the working tree is never
edited; the compiled extension of the installed build (``raft_msf/_C*.so``) is linked into the
copy, so nothing is rebuilt. A ``sitecustomize`` in the copy takes the editable install's import
hook out, so that ``import raft_msf`` (in the test process and in every subprocess a test
starts) loads the copy. Per mutant: apply it to the pristine copy, check it still parses, run
``pytest -x -q`` on its tests with a time limit, restore the file.

Outcomes: ``killed`` (a test failed, or the run exceeded its time limit: ``killed (timeout)``),
``survived`` (every test passed: the suite misses this bug), ``stale`` (the snippet is no longer
in the file exactly once: refresh the mutant), ``invalid`` (the mutant does not parse, or the
unmutated copy already fails those tests: fix the list or the tests first), ``equivalent`` (a
mutant listed with ``equivalent: true`` survived, as expected of a change that alters no
behaviour; not scored). Score = killed / (killed + survived).

Usage (from the repository root, in the package's virtual environment)::

    python tests/mutation/mutate.py                          # every mutant
    python tests/mutation/mutate.py --files raft_msf/inference.py raft_msf/weights.py
    python tests/mutation/mutate.py --ids recurrence_lookup_ignores_sf --timeout 600
    python tests/mutation/mutate.py --list                   # the mutants, nothing run

Exit status: 1 when a mutant survived (``--allow-survivors``: 0), 2 on an ``invalid`` mutant or
a bad argument, else 0; stale mutants are listed without failing the run (``--fail-on-stale``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import glob
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import yaml

REPO = Path(__file__).resolve().parents[2]
MUTANTS_FILE = Path(__file__).resolve().parent / "mutants.yaml"
#: Top-level entries of the repository copied for a run (what the tests import or read).
COPIED = ("raft_msf", "tests", "benchmarks", "pyproject.toml", "README.md", "docs")
#: Never copied: environments, build outputs, caches.
IGNORED = (".venv", "build", ".git", "__pycache__", ".pytest_cache", ".hypothesis", "*.so", "*.pyc")
#: Default time limit per mutant (seconds): the listed tests take 5-60 s on 2 busy cores.
DEFAULT_TIMEOUT_S = 300.0
FIELDS = ("id", "file", "original", "replacement", "tests")
OPTIONAL_FIELDS = ("note", "timeout", "equivalent")

# Loaded first by every Python process of a run (PYTHONPATH): drop the editable install's
# meta-path hook so that raft_msf resolves to the copy next to this file.
_SITECUSTOMIZE = '''\
import sys
sys.meta_path[:] = [f for f in sys.meta_path if not type(f).__module__.startswith("_editable_skbc_raft_msf")]
'''


@dataclasses.dataclass(frozen=True)
class Mutant:
    """One listed bug: in ``file`` (repository-relative), ``original`` becomes ``replacement``; ``tests``
    are pytest paths or node ids (repository-relative) expected to fail."""

    id: str
    file: str
    original: str
    replacement: str
    tests: Tuple[str, ...]
    note: str = ""
    timeout: Optional[float] = None
    equivalent: bool = False


def load_mutants(path: Path = MUTANTS_FILE) -> List[Mutant]:
    """The mutants of ``path``; ValueError naming the entry when one is malformed."""
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict) or not isinstance(data.get("mutants"), list):
        raise ValueError(f"{path}: expected a mapping with a 'mutants' list, got {type(data).__name__}")
    mutants, seen = [], set()
    for i, entry in enumerate(data["mutants"]):
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: mutant #{i} must be a mapping, got {type(entry).__name__}")
        missing = [k for k in FIELDS if k not in entry]
        unknown = sorted(set(entry) - set(FIELDS) - set(OPTIONAL_FIELDS))
        if missing or unknown:
            raise ValueError(f"{path}: mutant #{i} ({entry.get('id', '?')}): missing {missing}, unknown {unknown}")
        tests = entry["tests"]
        if isinstance(tests, str):
            tests = [tests]
        if not tests or not all(isinstance(t, str) and t for t in tests):
            raise ValueError(f"{path}: mutant {entry['id']}: tests must be a non-empty list of paths, got {tests!r}")
        if not all(isinstance(entry[k], str) for k in ("id", "file", "original", "replacement")):
            raise ValueError(f"{path}: mutant #{i}: id, file, original and replacement must be strings")
        if entry["id"] in seen:
            raise ValueError(f"{path}: duplicate mutant id {entry['id']!r}")
        if entry["original"] == entry["replacement"]:
            raise ValueError(f"{path}: mutant {entry['id']}: replacement equals the original")
        seen.add(entry["id"])
        timeout = entry.get("timeout")
        equivalent = entry.get("equivalent", False)
        if not isinstance(equivalent, bool):
            raise ValueError(f"{path}: mutant {entry['id']}: equivalent must be true or false, got {equivalent!r}")
        mutants.append(Mutant(entry["id"], entry["file"], entry["original"], entry["replacement"], tuple(tests),
                              str(entry.get("note", "")), None if timeout is None else float(timeout), equivalent))
    return mutants


def apply(source: str, mutant: Mutant) -> Optional[str]:
    """``source`` with the mutant applied, or None when its snippet does not occur exactly once (stale)."""
    if source.count(mutant.original) != 1:
        return None
    return source.replace(mutant.original, mutant.replacement, 1)


def parses(source: str, filename: str) -> bool:
    try:
        ast.parse(source, filename=filename)
    except SyntaxError:
        return False
    return True


def find_extension() -> List[Path]:
    """The built ``raft_msf/_C*.so`` and its torch-version stamp: an in-place build, else the installed one."""
    roots = [REPO / "raft_msf"]
    for directory in [*site.getsitepackages(), sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]:
        roots.append(Path(directory) / "raft_msf")
    for root in roots:
        found = sorted(glob.glob(str(root / "_C*.so")))
        if found:
            stamp = root / "_C_torch_version.txt"
            return [Path(found[0])] + ([stamp] if stamp.is_file() else [])
    raise FileNotFoundError("no built raft_msf/_C*.so found (in the repository or site-packages): build the package first")


def make_tree(dest: Path) -> Dict[str, str]:
    """Copy the repository to ``dest`` with the built extension linked in; returns the environment to run in it."""
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns(*IGNORED), symlinks=True)
        elif src.is_file():
            shutil.copy2(src, dest / name)
    for path in find_extension():
        target = dest / "raft_msf" / path.name
        if path.suffix == ".so":
            os.symlink(path, target)
        else:
            shutil.copy2(path, target)
    boot = dest / "_mutation_boot"
    boot.mkdir()
    (boot / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(boot), str(dest)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def check_tree(dest: Path, env: Dict[str, str]) -> None:
    """Fail unless ``import raft_msf`` in the copy's environment loads the copy (and its extension)."""
    res = subprocess.run([sys.executable, "-c", "import raft_msf, raft_msf._C; print(raft_msf.__file__)"],
                         cwd=dest, env=env, capture_output=True, text=True, timeout=300)
    where = res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ""
    if res.returncode != 0 or not Path(where).resolve().is_relative_to(dest.resolve()):
        raise RuntimeError(f"the copy at {dest} does not import as raft_msf (got {where!r}): {res.stderr[-2000:]}")


def run_tests(dest: Path, env: Dict[str, str], tests: Sequence[str], timeout: float) -> Tuple[str, float, str]:
    """(``passed`` | ``failed`` | ``timeout`` | ``error``, seconds, output tail) of ``pytest -x -q tests`` in the copy."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--no-header", *tests]
    start = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=dest, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return "timeout", time.perf_counter() - start, out[-1500:]
    seconds = time.perf_counter() - start
    tail = res.stdout.strip()[-1500:] + ("\n" + res.stderr.strip()[-500:] if res.stderr.strip() else "")
    if res.returncode == 0:
        return "passed", seconds, tail
    if res.returncode == 1:
        return "failed", seconds, tail
    return "error", seconds, tail  # 2-5: interrupted, internal error, usage error, nothing collected


def select(mutants: Sequence[Mutant], files: Sequence[str], ids: Sequence[str]) -> List[Mutant]:
    files = {Path(f).as_posix() for f in files}
    chosen = [m for m in mutants if (not files or m.file in files) and (not ids or m.id in ids)]
    unknown = set(ids) - {m.id for m in mutants}
    if unknown:
        raise ValueError(f"unknown mutant id(s): {', '.join(sorted(unknown))}")
    return chosen


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", nargs="+", default=[], help="only mutants of these files (repository-relative)")
    parser.add_argument("--ids", nargs="+", default=[], help="only these mutant ids")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per mutant (default %(default)s)")
    parser.add_argument("--list", action="store_true", help="list the selected mutants and whether they apply; run nothing")
    parser.add_argument("--allow-survivors", action="store_true", help="exit 0 even when mutants survive")
    parser.add_argument("--fail-on-stale", action="store_true", help="exit 1 when a mutant is stale")
    parser.add_argument("--keep", action="store_true", help="keep the temporary copy (its path is printed)")
    parser.add_argument("--verbose", action="store_true", help="print the test output of every mutant")
    args = parser.parse_args(argv)
    try:
        mutants = select(load_mutants(), args.files, args.ids)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not mutants:
        print("no mutant selected", file=sys.stderr)
        return 0

    sources = {m.file: (REPO / m.file).read_text() for m in mutants if (REPO / m.file).is_file()}
    if args.list:
        for m in mutants:
            state = "applies" if m.file in sources and apply(sources[m.file], m) is not None else "STALE"
            print(f"{m.id:44s} {m.file:34s} {state:8s} {' '.join(m.tests)}")
        return 0

    results: List[Tuple[Mutant, str, float]] = []
    tmp = Path(tempfile.mkdtemp(prefix="raft_msf_mutation_"))
    try:
        env = make_tree(tmp)
        check_tree(tmp, env)
        print(f"copy of the repository: {tmp}")
        baseline: Dict[Tuple[str, ...], str] = {}
        for n, m in enumerate(mutants, 1):
            label = f"[{n}/{len(mutants)}] {m.id}"
            target = tmp / m.file
            if not target.is_file():
                results.append((m, "stale", 0.0))
                print(f"{label}: stale (no file {m.file})", flush=True)
                continue
            pristine = target.read_text()
            mutated = apply(pristine, m)
            if mutated is None:
                results.append((m, "stale", 0.0))
                print(f"{label}: stale (the original snippet occurs {pristine.count(m.original)} times in {m.file})",
                      flush=True)
                continue
            if m.file.endswith(".py") and not parses(mutated, m.file):
                results.append((m, "invalid", 0.0))
                print(f"{label}: invalid (the mutated file does not parse)", flush=True)
                continue
            timeout = m.timeout or args.timeout
            if m.tests not in baseline:  # the unmutated copy must pass these tests, or a failure proves nothing
                state, seconds, tail = run_tests(tmp, env, m.tests, timeout)
                baseline[m.tests] = state
                print(f"    (unmutated copy: {' '.join(m.tests)}: {state} in {seconds:.0f} s)", flush=True)
                if state != "passed":
                    print(tail, flush=True)
            if baseline[m.tests] != "passed":
                results.append((m, "invalid", 0.0))
                print(f"{label}: invalid (the unmutated copy does not pass its tests)", flush=True)
                continue
            target.write_text(mutated)
            try:
                state, seconds, tail = run_tests(tmp, env, m.tests, timeout)
            finally:
                target.write_text(pristine)
            outcome = {"passed": "survived", "failed": "killed", "timeout": "killed (timeout)"}.get(state, "invalid")
            if m.equivalent and outcome != "invalid":
                outcome = "equivalent" if outcome == "survived" else "killed (listed as equivalent: re-check)"
            results.append((m, outcome, seconds))
            print(f"{label}: {outcome} in {seconds:.0f} s", flush=True)
            if args.verbose or outcome in ("survived", "invalid") or "re-check" in outcome:
                print("    " + tail.replace("\n", "\n    "), flush=True)
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    counts: Dict[str, int] = {}
    for _, outcome, _ in results:
        key = "killed" if outcome.startswith("killed") else outcome
        counts[key] = counts.get(key, 0) + 1
    print("\nmutant                                       outcome            seconds")
    for m, outcome, seconds in results:
        print(f"{m.id:44s} {outcome:18s} {seconds:7.0f}")
    killed, survived = counts.get("killed", 0), counts.get("survived", 0)
    scored = killed + survived
    score = f"{killed}/{scored} = {100.0 * killed / scored:.0f} %" if scored else "n/a"
    print(f"\nscore {score} killed; survived {survived}, stale {counts.get('stale', 0)}, invalid {counts.get('invalid', 0)}, "
          f"equivalent {counts.get('equivalent', 0)} (not scored)")
    for m, outcome, _ in results:
        if outcome in ("survived", "stale", "invalid", "equivalent"):
            print(f"  {outcome}: {m.id} ({m.file}): {m.note or m.replacement.strip()}")
    if counts.get("invalid"):
        return 2
    if survived and not args.allow_survivors:
        return 1
    if counts.get("stale") and args.fail_on_stale:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
