"""Keep imports and commands quiet on machines without system FFmpeg libraries.

lerobot picks torchcodec for decoding when the package is installed, and logs a long traceback
when its shared libraries cannot load. Where torchcodec cannot load we mark it unavailable and
drop lerobot's warning about it, so lerobot falls back to PyAV silently. SVT-AV1 prints its
configuration banner to stderr unless told otherwise.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
import logging
import os

_done = False


class _DropTorchcodecNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "torchcodec" not in record.getMessage()


def torchcodec_loads() -> bool:
    """Whether torchcodec can load here, judged without importing it (that would pull in torch).

    torchcodec needs the system FFmpeg libraries (libavutil and friends); without them it
    cannot load, whatever else is installed.
    """
    if importlib.util.find_spec("torchcodec") is None:
        return False
    return ctypes.util.find_library("avutil") is not None


def quiet_video_stack() -> None:
    """Idempotent: silence SVT-AV1, and hide torchcodec where it cannot load."""
    global _done
    if _done:
        return
    _done = True
    os.environ.setdefault("SVT_LOG", "1")  # errors only
    if not torchcodec_loads():
        # lerobot then falls back to PyAV; its notice (with the loader's traceback) is dropped.
        logging.getLogger("lerobot.utils.import_utils").addFilter(_DropTorchcodecNotice())


def video_backend() -> str:
    """The decoder lerobot should use here: torchcodec where it loads, else PyAV."""
    quiet_video_stack()
    return "torchcodec" if torchcodec_loads() else "pyav"
