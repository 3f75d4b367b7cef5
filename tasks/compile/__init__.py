"""compile stage: replicate-before-downsample + geometric consistency -> an accelerated LeRobot dataset.

See :mod:`tasks.compile.stage` for the outputs and :mod:`tasks.compile.rbd` for the method.
"""

from tasks.compile.labels import LabelsError, load_frame_codes
from tasks.compile.rbd import action_frames, chunk_horizons, plan_replicas, recommend_horizon
from tasks.compile.stage import compile_dataset

__all__ = [
    "LabelsError",
    "action_frames",
    "chunk_horizons",
    "compile_dataset",
    "load_frame_codes",
    "plan_replicas",
    "recommend_horizon",
]
