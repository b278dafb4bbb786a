"""`mjx`: mujoco.mjx imported without the notice its optional Warp backend prints when Warp is absent.

mujoco-mjx 3.17 prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout on
import unless NVIDIA Warp is installed. This project runs MJX's JAX implementation only, so on a machine
without Warp the two lines read like an error at the top of every command; they are dropped here, and any
other output of the import is passed through unchanged.
"""
from __future__ import annotations

import contextlib
import io
import sys

WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _import_quietly():
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx as module
    kept = [line for line in captured.getvalue().splitlines(keepends=True) if not line.startswith(WARP_NOTICES)]
    sys.stdout.write("".join(kept))
    return module


mjx = _import_quietly()
