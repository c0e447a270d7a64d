"""Warp initialisation shared by every module that launches kernels."""

import logging
import os

import warp as wp

wp.config.log_level = logging.WARNING
_ready = False


def init_warp(device: str = "cpu") -> "wp.Device":
    """Initialise Warp once, quietly, and return the device (clear error if absent)."""
    global _ready
    if not _ready:
        if str(device).startswith("cpu"):
            _init_without_driver_warning()
        else:
            wp.init()
        _ready = True
    try:
        return wp.get_device(device)
    except Exception as exc:  # Warp raises a bare RuntimeError for unknown devices
        from .errors import WarpradError

        raise WarpradError(None, f"Warp device '{device}' is not available: {exc}") from None


def _init_without_driver_warning():
    # Warp's native code prints a CUDA-driver warning to fd 2 on machines without
    # a GPU; a CPU bake does not need the driver, so that line is only noise.
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
