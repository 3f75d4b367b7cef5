"""Which video backend lerobot can use on this machine, decided without importing torch.

    video_backend_here()  # None: torchcodec (lerobot's default) loads; "pyav": it cannot, use PyAV

Used by the printed ``lerobot-train`` commands (:mod:`flows.lerobot_commands`), the report and the
viewers, so that a command printed here runs here.
"""

from __future__ import annotations

from pathlib import Path

# The FFmpeg libraries each of torchcodec's builds links (``readelf -d libtorchcodec_coreN.so``, NEEDED),
# by FFmpeg major version, in the order torchcodec tries them.
TORCHCODEC_FFMPEG: dict[int, tuple[str, ...]] = {
    8: ("libavutil.so.60", "libavcodec.so.62", "libavformat.so.62", "libavdevice.so.62", "libavfilter.so.11",
        "libswscale.so.9", "libswresample.so.6"),
    7: ("libavutil.so.59", "libavcodec.so.61", "libavformat.so.61", "libavdevice.so.61", "libavfilter.so.10",
        "libswscale.so.8", "libswresample.so.5"),
    6: ("libavutil.so.58", "libavcodec.so.60", "libavformat.so.60", "libavdevice.so.60", "libavfilter.so.9",
        "libswscale.so.7", "libswresample.so.4"),
    5: ("libavutil.so.57", "libavcodec.so.59", "libavformat.so.59", "libavdevice.so.59", "libavfilter.so.8",
        "libswscale.so.6", "libswresample.so.4"),
    4: ("libavutil.so.56", "libavcodec.so.58", "libavformat.so.58", "libavdevice.so.58", "libavfilter.so.7",
        "libswscale.so.5", "libswresample.so.3"),
}  # fmt: skip


def video_backend_here() -> str | None:
    """``pyav`` where torchcodec (lerobot's default video backend) cannot load, else ``None``.

    Decided without importing torch (a second or more): torchcodec loads the first of its per-FFmpeg
    builds whose FFmpeg shared libraries the system has, so this asks the dynamic loader for the same
    libraries.
    """
    import ctypes
    import importlib.util

    spec = importlib.util.find_spec("torchcodec")
    if spec is None or not spec.submodule_search_locations:
        return "pyav"
    package = Path(next(iter(spec.submodule_search_locations)))
    for major, libraries in TORCHCODEC_FFMPEG.items():
        if not (package / f"libtorchcodec_core{major}.so").is_file():
            continue
        try:
            for lib in libraries:
                ctypes.CDLL(lib)
        except OSError:
            continue
        return None
    return "pyav"
