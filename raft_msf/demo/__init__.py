"""``raft-msf demo``: synthetic KITTI-format data, self-supervised training, KITTI-metric report.

:mod:`.config` holds the options and presets, :mod:`.run` the pipeline, :mod:`.report` the
report's text and pictures.
"""

from .config import DEMO_PRESETS, DemoConfig, demo_config
from .run import run_demo

__all__ = ["DemoConfig", "DEMO_PRESETS", "demo_config", "run_demo"]
