"""Shared helper of the bench scripts: median wall time of repeated calls."""

import time

import numpy as np


def median_time(fn, repeat, clock=time.perf_counter):
    """Median seconds of ``repeat`` calls of ``fn`` after one warm-up call, on ``clock``
    (wall time by default; ``time.thread_time`` for the calling thread's CPU time)."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return float(np.median(times))


def interleaved_median_times(fns, repeat):
    """Median seconds of each of ``fns`` over ``repeat`` rounds that call every one in turn
    (after one warm-up call each), so a slow moment of a noisy machine falls on all of them."""
    for fn in fns:
        fn()
    times = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in times]
