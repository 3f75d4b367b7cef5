"""relations stage: ``center_3d`` and gripper–object distances ``r_t``; see :mod:`tasks.relations.compute`."""
