"""Shared timing helper of the benchmark scripts."""

import statistics
import time


def time_calls(fn, sync, inner, repeats, warmup=3, latency_repeats=None):
    """(throughput ms per call, latency ms per synced call), medians after ``warmup`` batches.

    Throughput: ``repeats`` batches of ``inner`` back-to-back calls, one ``sync()`` per batch.
    Latency: single calls each followed by ``sync()`` (``latency_repeats``, default 4·repeats).
    """
    for _ in range(warmup):
        for _ in range(inner):
            fn()
        sync()
    thr = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        sync()
        thr.append((time.perf_counter() - t0) * 1e3 / inner)
    lat = []
    for _ in range(latency_repeats or repeats * 4):
        t0 = time.perf_counter()
        fn()
        sync()
        lat.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(thr), statistics.median(lat)
