"""tracks stage: per-frame entity detections per camera (``build_tracks``); see :mod:`tasks.tracks.build`."""

from tasks.tracks.build import BACKENDS, TRACKS_FILE, build_tracks, camera_matches, select_cameras

__all__ = ["BACKENDS", "TRACKS_FILE", "build_tracks", "camera_matches", "select_cameras"]
