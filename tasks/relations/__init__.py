"""relations stage: ``center_3d`` and gripper–object distances ``r_t``; see :mod:`tasks.relations.compute`."""

from tasks.relations.compute import (
    CENTERS_FILE,
    RELATIONS_FILE,
    CameraCalibration,
    back_project,
    camera_calibrations,
    camera_matrices,
    compute_relations,
    normalised_rays,
    select_camera,
)

__all__ = [
    "CENTERS_FILE",
    "RELATIONS_FILE",
    "CameraCalibration",
    "back_project",
    "camera_calibrations",
    "camera_matrices",
    "compute_relations",
    "normalised_rays",
    "select_camera",
]
