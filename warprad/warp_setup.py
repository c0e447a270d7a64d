"""Warp initialisation shared by every module that launches kernels."""

import logging
import os
import threading

import numpy as np
import warp as wp

wp.config.log_level = logging.WARNING
_ready = False
_init_lock = threading.Lock()  # threads of one bake may be first to need Warp at once: one initialises it
# Module options for every warprad kernel module (wp.set_module_options(FORWARD_ONLY)):
# nothing warprad launches is differentiated, and without adjoint code a cold
# compile takes less than half the time. warp.config is left alone: it belongs to
# the host application.
FORWARD_ONLY = {"enable_backward": False}
# Rays per kernel launch: small enough that the launches balance across the CPU threads,
# large next to the ~30 us launch cost.
RAYS_PER_LAUNCH = 1 << 18


def row_list(rows, device) -> "wp.array":
    """The kernels' view of a list of patches to launch over (raytrace.row_patch): ``rows`` as int32, or an
    empty array where ``rows`` is None (every patch, row i patch i)."""
    return wp.array(np.zeros(0, np.int32) if rows is None else np.asarray(rows, np.int32), device=device)


def host_array(values, dtype, device) -> "wp.array":
    """``values`` as a Warp array of ``dtype`` on ``device`` for a kernel to read: C-contiguous in ``dtype``'s
    NumPy scalar type, the NumPy memory itself on a CPU where it already is (Warp keeps a reference to it;
    nothing is copied), a copy on a GPU."""
    scalar = wp.dtype_to_numpy(getattr(dtype, "_wp_scalar_type_", dtype))
    return wp.array(np.ascontiguousarray(values, dtype=scalar), dtype=dtype, device=device, copy=not device.is_cpu)


def init_warp(device: str = "cpu") -> "wp.Device":
    """Initialise Warp once, quietly, and return the device (clear error if absent)."""
    global _ready
    if not _ready:
        with _init_lock:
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


def over_row_ranges(device, module: str, count: int, rows_per_range: int, work) -> list:
    """``work(lo, hi)`` over [0, count) in chunks, from one Python thread per CPU core.

    ``module`` (a module's name) holds the kernels ``work`` launches: it is
    compiled or loaded first, so threads never race to build it.

    Warp runs a CPU kernel as one serial loop, but a launch releases the GIL, so
    disjoint row ranges launched from threads use every core. Each range must
    write only its own outputs (CPU atomics are not atomic across threads).
    On a GPU one thread launches the ranges in turn. Returns the results in order.
    """
    return list(iter_row_ranges(device, module, count, rows_per_range, work))


def iter_row_ranges(device, module: str, count: int, rows_per_range: int, work):
    """``over_row_ranges`` as an iterator: each result in order as soon as it and those before it are done,
    so the caller can consume (and free) a range's output while later ranges run."""
    from concurrent.futures import ThreadPoolExecutor

    wp.load_module(module, device=device)
    ranges = [(lo, min(count, lo + rows_per_range)) for lo in range(0, count, max(1, rows_per_range))]
    workers = (os.cpu_count() or 1) if device.is_cpu else 1
    if workers == 1 or len(ranges) <= 1:
        yield from (work(lo, hi) for lo, hi in ranges)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(lambda r: work(*r), ranges)


def concatenated_row_ranges(device, module: str, count: int, rows_per_range: int, work) -> tuple:
    """``over_row_ranges`` for a ``work(lo, hi)`` that returns a tuple of per-row arrays:
    each of them concatenated over the ranges, in row order."""
    parts = over_row_ranges(device, module, count, rows_per_range, work)
    return tuple(np.concatenate([part[k] for part in parts]) for k in range(len(parts[0]))) if parts else ()
