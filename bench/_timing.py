"""Shared helper of the bench scripts: median wall time of repeated calls."""

import time

import numpy as np


def median_time(fn, repeat):
    """Median seconds of ``repeat`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
