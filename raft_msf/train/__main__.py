"""``python -m raft_msf.train --config FILE [key=value ...] [--resume] [--finetune]`` (torchrun-friendly)."""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m raft_msf.train", description="Train (or fine-tune) RAFT-MSF.")
    parser.add_argument("--config", default=None, help="training YAML (default: built-in defaults)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in output_dir")
    parser.add_argument("--finetune", action="store_true", help="semi-supervised fine-tuning instead of self-supervised training")
    parser.add_argument("overrides", nargs="*", help="key.sub=value overrides, e.g. total_steps=100 optim.lr=2e-4")
    args = parser.parse_args(argv)

    from .config import ConfigError, load_train_config
    from .distributed import exit_worker, is_distributed

    try:
        cfg = load_train_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.finetune:
        from .finetune import finetune as run
    else:
        from .trainer import train as run
    code = 0
    try:
        result = run(cfg, resume=args.resume)
        if result.output_dir is not None:
            print(f"[raft_msf.train] done: step {result.final_step}, outputs in {result.output_dir}", flush=True)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    if is_distributed():
        exit_worker(code)  # BUILD.md: a plain interpreter exit of gloo workers sometimes aborts
    return code


if __name__ == "__main__":
    sys.exit(main())
