"""`langsurf train --stage N`: optimise Gaussians against the posed photos of `scene.h5`.

The loop lives in `langsurf.training.loop`, each stage's spec beside it (`training/stage1.py`); this module
checks the stage number and the order of the stages, then runs the spec.
"""

from __future__ import annotations

from langsurf.errors import LangsurfError
from langsurf.progress import Progress, no_progress
from langsurf.training.loop import TrainPaths, TrainResult, run_stage
from langsurf.training.stage1 import Stage1, TrainConfig
from langsurf.training.stage2 import Stage2, Stage2Config
from langsurf.training.stage3 import Stage3, Stage3Config

STAGES = (1, 2, 3)

__all__ = ["STAGES", "Stage2Config", "Stage3Config", "TrainConfig", "TrainPaths", "TrainResult", "run_train"]


def run_train(
    paths: TrainPaths, config: TrainConfig | Stage2Config | Stage3Config, progress: Progress = no_progress, resume: bool = False,
    force: bool = False, replace_stale: bool = False,
) -> TrainResult:
    """Train the stage of `config` (TrainConfig: 1, Stage2Config: 2, Stage3Config: 3). `replace_stale` (for
    `langsurf run`): a PLY or checkpoint that langsurf made from other inputs or options is replaced, not refused."""
    if config.stage not in STAGES:
        raise LangsurfError(f"--stage must be one of {', '.join(map(str, STAGES))}, got {config.stage}")
    spec = {1: Stage1, 2: Stage2, 3: Stage3}[config.stage](config)
    return run_stage(spec, paths, progress, resume, force, replace_stale)
