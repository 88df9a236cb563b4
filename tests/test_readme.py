"""README.md against the code: (a) its test command is the one ``.ci/run`` runs, (b) every
``raft-msf <subcommand>`` it shows exists in the CLI parser with every ``--flag`` shown next to it,
(c) every repository path it names exists.

What the checks read (simple rules, so that whoever edits the README can follow them):

* Commands: each line of a fenced code block and each inline code span, split at ``&&``, ``||``,
  ``;`` and ``|`` and cut at a `` #`` comment. A piece whose first word is ``raft-msf`` names the
  subcommand after it and the ``--flags`` in the rest of the piece.
* Flags in prose: an inline code span that starts with ``--`` belongs to the last
  ``raft-msf <subcommand>`` span before it in the same paragraph (``Options (`raft-msf demo
  --help`): `--preset long`, ...``); a ``--`` span with no such span before it is not checked.
* Paths: markdown link targets that are not URLs or anchors, and the words of code spans and code
  blocks that contain a ``/`` and start with one of :data:`REPO_ROOTS`. A component with ``<``,
  ``*``, ``{`` or ``…`` ends the checked part (``csrc/ops/<op>.cpp`` checks ``csrc/ops``);
  ``file.py::name`` also checks that ``file.py`` defines ``name``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

from raft_msf.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI_RUN = ROOT / ".ci" / "run"

#: Top-level folders whose paths the README may name; a path starting elsewhere (``demo_out/``,
#: ``data/synthetic``, ``/kitti_raw``) is an example of the user's files, not checked.
REPO_ROOTS = (".ci", "benchmarks", "build_support", "csrc", "docs", "raft_msf", "tests")
TEST_MARKER = "<!-- test-command -->"
MAIN_MARKER = "<!-- main-command -->"

_FENCE = re.compile(r"^```.*?$(.*?)^```\s*$", re.M | re.S)
_SPAN = re.compile(r"`([^`]+)`")
_FLAG = re.compile(r"(?<![\w-])--[A-Za-z][\w-]*")
_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
_SEPARATORS = re.compile(r"&&|\|\||;|\|")
_PATH_STRIP = "()[]{},;:'\"`"


# ---- parsing the README ------------------------------------------------------------------------
def _split_fences(text: str) -> Tuple[List[str], str]:
    """(the code blocks' bodies, the text outside them with each block replaced by a blank line)."""
    blocks = [m.group(1) for m in _FENCE.finditer(text)]
    return blocks, _FENCE.sub("\n\n", text)


def _command_pieces(code: str) -> List[str]:
    """The shell pieces of one line or span: split at && || ; |, comments cut off."""
    code = re.split(r"\s#", " " + code, maxsplit=1)[0]
    return [piece.strip() for piece in _SEPARATORS.split(code) if piece.strip()]


def _raft_msf_command(piece: str):
    """(subcommand, flags) when the piece is a ``raft-msf`` command, else None."""
    words = piece.split()
    if len(words) < 2 or words[0] != "raft-msf":  # a bare `raft-msf` names the program, no subcommand
        return None
    return words[1], set(_FLAG.findall(" ".join(words[2:])))


def shown_commands(text: str) -> Dict[str, Set[str]]:
    """Every ``raft-msf`` subcommand the README text shows -> the flags shown with it."""
    shown: Dict[str, Set[str]] = {}

    def add(command):
        sub, flags = command
        shown.setdefault(sub, set()).update(flags)

    blocks, prose = _split_fences(text)
    for block in blocks:
        for line in block.splitlines():
            for piece in _command_pieces(line):
                command = _raft_msf_command(piece)
                if command:
                    add(command)
    for paragraph in re.split(r"\n\s*\n", prose):
        current = None
        for span in _SPAN.findall(paragraph):
            span = " ".join(span.split())
            for piece in _command_pieces(span):
                command = _raft_msf_command(piece)
                if command:
                    add(command)
                    current = command[0]
                elif piece.startswith("--") and current is not None:
                    add((current, set(_FLAG.findall(piece))))
    return shown


def named_paths(text: str) -> Set[str]:
    """Link targets and repository-looking paths (see the module docstring) the README names."""
    paths = set()
    for target in _LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        paths.add(target.split("#", 1)[0])
    blocks, prose = _split_fences(text)
    words = [w for chunk in blocks + _SPAN.findall(prose) for w in chunk.split()]
    for word in words:
        word = word.strip(_PATH_STRIP).rstrip(".")  # a sentence's full stop, not a leading .ci
        if "/" in word and word.split("/", 1)[0] in REPO_ROOTS:
            paths.add(word)
    return paths


def command_after_marker(text: str, marker: str) -> List[str]:
    """The lines of the fenced block that directly follows ``marker`` (as .ci/run reads it)."""
    lines = text.splitlines()
    assert lines.count(marker) == 1, f"README must hold {marker!r} exactly once, found {lines.count(marker)}"
    start = lines.index(marker) + 1
    assert start < len(lines) and lines[start].startswith("```"), f"the line after {marker!r} must open a code block"
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("```")), None)
    assert end is not None, f"the code block after {marker!r} is not closed"
    return lines[start + 1:end]


# ---- what the code offers ----------------------------------------------------------------------
def cli_options() -> Dict[str, Set[str]]:
    """Every subcommand of ``raft-msf`` -> its option strings (``--help`` included)."""
    parser = build_parser()
    subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(subparsers) == 1, "raft_msf.cli.build_parser() should have one set of subcommands"
    return {name: set(sub._option_string_actions) for name, sub in subparsers[0].choices.items()}


def command_problems(text: str, options: Dict[str, Set[str]]) -> List[str]:
    problems = []
    for sub, flags in sorted(shown_commands(text).items()):
        if sub not in options:
            problems.append(f"raft-msf {sub!r}: no such subcommand (have: {', '.join(sorted(options))})")
            continue
        problems += [f"raft-msf {sub} {flag}: no such option" for flag in sorted(flags - options[sub])]
    return problems


def path_problems(text: str, root: Path) -> List[str]:
    problems = []
    for path in sorted(named_paths(text)):
        file_part, _, name = path.partition("::")
        parts = []
        for part in file_part.split("/"):
            if any(c in part for c in "<*{…"):
                break
            parts.append(part)
        target = root.joinpath(*[p for p in parts if p])
        if not target.exists():
            problems.append(f"{path}: {target.relative_to(root)} does not exist")
        elif name and target.is_file() and not re.search(rf"^\s*(def|class)\s+{re.escape(name)}\b",
                                                          target.read_text(), flags=re.M):
            problems.append(f"{path}: {file_part} defines no {name}")
    return problems


def ci_awk_program(ci_text: str) -> str:
    """The awk program with which .ci/run extracts the test command from README.md."""
    found = re.findall(r"^cmd=\$\(awk '([^']+)' README\.md\)$", ci_text, flags=re.M)
    assert len(found) == 1, f".ci/run should extract the command with one `cmd=$(awk '...' README.md)`, found {found}"
    return found[0]


def awk_extract(program: str, readme: Path) -> str:
    if shutil.which("awk") is None:
        pytest.skip("awk is not installed: .ci/run's extraction cannot be replayed")
    return subprocess.run(["awk", program, str(readme)], check=True, capture_output=True, text=True).stdout.rstrip("\n")


# ---- (a) the test command ----------------------------------------------------------------------
def test_readme_test_command_is_the_one_ci_runs():
    ci_text = CI_RUN.read_text()
    program = ci_awk_program(ci_text)
    assert TEST_MARKER in program, f".ci/run's awk program should look for {TEST_MARKER!r}: {program}"
    assert re.search(r'bash -euo pipefail -c "\$cmd"', ci_text), ".ci/run should run the extracted $cmd"
    text = README.read_text()
    block = command_after_marker(text, TEST_MARKER)
    assert len(block) == 1, f"the test command must be one line (.ci/run reads one), got {len(block)}"
    assert "python -m pytest" in block[0], f"the test command should run the suite: {block[0]}"
    assert awk_extract(program, README) == block[0]

    # the same awk program on the main command's marker: the main command is one line as well
    main = command_after_marker(text, MAIN_MARKER)
    assert len(main) == 1 and main[0].endswith("raft-msf demo"), f"main command: {main}"
    assert awk_extract(program.replace(TEST_MARKER, MAIN_MARKER), README) == main[0]


def test_a_two_line_test_command_is_caught(tmp_path):
    text = README.read_text()
    command = command_after_marker(text, TEST_MARKER)[0]
    planted = tmp_path / "README.md"
    planted.write_text(text.replace(command, command + "\necho a second line", 1))
    block = command_after_marker(planted.read_text(), TEST_MARKER)
    assert len(block) == 2 and awk_extract(ci_awk_program(CI_RUN.read_text()), planted) == command


# ---- (b) subcommands and flags -----------------------------------------------------------------
def test_readme_raft_msf_commands_exist_with_their_flags():
    shown = shown_commands(README.read_text())
    assert "demo" in shown, "the main command's `raft-msf demo` was not found: the parsing rules broke"
    problems = command_problems(README.read_text(), cli_options())
    assert not problems, "README.md shows what the CLI does not have:\n" + "\n".join(problems)


@pytest.mark.parametrize("planted, expected", [
    ("\n```bash\nraft-msf infer A B --weights W --no-such-flag 3   # a comment --not-read\n```\n",
     "raft-msf infer --no-such-flag: no such option"),
    ("\nRun `raft-msf eval --root R --bogus` to score.\n", "raft-msf eval --bogus: no such option"),
    ("\nOptions (`raft-msf demo --help`): `--train-steps 9`, `--not-a-demo-option 1`.\n",
     "raft-msf demo --not-a-demo-option: no such option"),
    ("\n```bash\npip install x && raft-msf nonsense --x\n```\n", "raft-msf 'nonsense': no such subcommand"),
])
def test_a_planted_unknown_flag_or_subcommand_is_reported(planted, expected):
    problems = command_problems(README.read_text() + planted, cli_options())
    assert any(p.startswith(expected) for p in problems), problems


def test_prose_flags_without_a_command_and_comments_are_not_attributed():
    text = "`--no-build-isolation` is pip's.\n\n```bash\nraft-msf infer A B   # --not-a-flag here\n```\n"
    assert shown_commands(text) == {"infer": set()}


# ---- (c) paths ---------------------------------------------------------------------------------
def test_readme_paths_exist():
    paths = named_paths(README.read_text())
    assert any(p.startswith("docs/") for p in paths), "no docs/ link found: the parsing rules broke"
    problems = path_problems(README.read_text(), ROOT)
    assert not problems, "README.md names paths that do not exist:\n" + "\n".join(problems)


@pytest.mark.parametrize("planted, expected", [
    ("\nSee [the notes](docs/no_such_notes.md#part).\n", "docs/no_such_notes.md"),
    ("\nThe code is in `raft_msf/no_such_module.py`.\n", "raft_msf/no_such_module.py"),
    ("\n```\nbenchmarks/no_such_dir/      what it holds\n```\n", "benchmarks/no_such_dir/"),
    ("\n(`tests/test_cli.py::test_no_such_test`)\n", "tests/test_cli.py::test_no_such_test"),
])
def test_a_planted_missing_path_is_reported(planted, expected):
    problems = path_problems(README.read_text() + planted, ROOT)
    assert any(p.startswith(expected + ":") for p in problems), problems


def test_user_paths_urls_and_placeholders_are_not_checked():
    text = ("[site](https://example.com/a/b) [anchor](#use) `demo_out/train/weights` "
            "`data/synthetic` `/kitti_raw` `csrc/ops/<op>.cpp` `raft_msf/*.py`\n")
    assert path_problems(text, ROOT) == []
