"""`langsurf train --stage N`: optimise Gaussians against the posed photos of `scene.h5`.

The loop lives in `langsurf.training.loop`, each stage's spec beside it (`training/stage1.py`); this module
checks the stage number and the order of the stages, then runs the spec.
"""

from __future__ import annotations

from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.progress import Progress, no_progress
from langsurf.training.loop import TrainPaths, TrainResult, run_stage
from langsurf.training.stage1 import Stage1, TrainConfig

STAGES = (1, 2, 3)

__all__ = ["STAGES", "TrainConfig", "TrainPaths", "TrainResult", "run_train"]


def run_train(paths: TrainPaths, config: TrainConfig, progress: Progress = no_progress, resume: bool = False, force: bool = False) -> TrainResult:
    """Train stage `config.stage`. Stages 2 and 3 are not implemented yet."""
    if config.stage not in STAGES:
        raise LangsurfError(f"--stage must be one of {', '.join(map(str, STAGES))}, got {config.stage}")
    if config.stage != 1:
        previous = paths.out.parent / scene_folder.stage_ply(config.stage - 1)
        if not previous.is_file():
            raise LangsurfError(f"{previous} not found: run `langsurf train --stage {config.stage - 1}` first")
        raise LangsurfError(f"stage {config.stage} is not implemented yet")
    return run_stage(Stage1(config), paths, progress, resume, force)
