"""tracks stage: per-frame entity masks per camera; see :mod:`tasks.tracks.build` (the stage) and its
backends :mod:`tasks.tracks.grounded_sam2` and the oracle in :mod:`tasks.tracks.build`."""
