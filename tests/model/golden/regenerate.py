"""Rewrite tests/model/golden/recurrence.json from the current model (atomically).

Usage, from the repository root, after a deliberate change of the model's numbers::

    python tests/model/golden/regenerate.py

It runs the same computation as tests/model/test_golden_recurrence.py (the plain model, the
default kernels) and prints the largest change against the file it replaces.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.model.test_golden_recurrence import GOLDEN_PATH, check_against, compute_summary  # noqa: E402


#: Significant digits stored: float32 carries about 7; the tolerances are far above the rounding.
DIGITS = 9


def _rounded(x):
    if isinstance(x, float):
        return float(f"{x:.{DIGITS}g}")
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def format_summary(summary: dict) -> str:
    """JSON with one line per top-level entry, per iteration and per map (diff-friendly, small)."""
    lines = []
    for key, value in _rounded(summary).items():
        if key == "iterations":
            its = [",\n".join(f'    "{kind}": {json.dumps(m)}' for kind, m in it.items()) for it in value]
            lines.append(f'  "{key}": [\n' + ",\n".join("   {\n" + it + "\n   }" for it in its) + "\n  ]")
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def write_atomically(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main() -> int:
    summary = compute_summary()
    if GOLDEN_PATH.is_file():
        changes = check_against(json.loads(GOLDEN_PATH.read_text()), summary)
        print(f"{len(changes)} summaries changed beyond the test's tolerances" + (":" if changes else ""))
        for line in changes[:20]:
            print("  " + line)
    text = format_summary(summary)
    json.loads(text)  # well formed
    write_atomically(GOLDEN_PATH, text)
    print(f"wrote {GOLDEN_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
