"""Shared helpers of the benchmarks: one-thread setup, timing, figures, JSON output."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.host import cpu_model
from common.stats import percentiles_ms


def single_thread(torch: bool = False) -> None:
    """Pin OpenCV (and torch, when asked or already loaded) to one thread: the figures
    are per core, and a busy machine would otherwise make them noisy."""
    import cv2

    cv2.setNumThreads(1)
    if torch or "torch" in sys.modules:
        import torch as _torch

        _torch.set_num_threads(1)


def time_calls(fn: Callable[[int], object], n: int, warmup: int = 10) -> np.ndarray:
    """Seconds per call of ``fn(i)`` for i in 0..n-1, after ``warmup`` untimed calls."""
    for i in range(warmup):
        fn(i)
    out = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def summary(prefix: str, seconds: np.ndarray) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    percentiles = percentiles_ms(seconds, (50, 90), digits=4)
    return {
        f"{prefix}_ms_median": percentiles["p50"],
        f"{prefix}_ms_p90": percentiles["p90"],
        f"{prefix}_ms_mean": round(float(ms.mean()), 4),
        f"{prefix}_calls": int(ms.size),
    }


def machine() -> dict[str, object]:
    import cv2

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }


def write_json(path: Path, bench: str, figures: dict, settings: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "bench": bench,
        "figures": figures,
        "settings": settings,
        "machine": machine(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path.write_text(json.dumps(payload, indent=2) + "\n")


def loopback_endpoint() -> str:
    """A Zenoh endpoint on a TCP port of 127.0.0.1 that was free a moment ago."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"
