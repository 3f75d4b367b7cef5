"""relations stage: ``center_3d`` and gripper–object distances ``r_t``; see :mod:`tasks.relations.compute`."""

from tasks.relations.compute import (
    CENTERS_FILE,
    RELATIONS_FILE,
    back_project,
    camera_matrices,
    compute_relations,
    select_camera,
)

__all__ = [
    "CENTERS_FILE",
    "RELATIONS_FILE",
    "back_project",
    "camera_matrices",
    "compute_relations",
    "select_camera",
]
