"""Offline pipeline speed (issue 2): fit on two 60 s recordings, batch decoding, one streaming step.

Run: ``.venv/bin/python benchmarks/bench_pipeline.py``.  Prints absolute figures and ratios against
baselines measured in the same process (real time for decoding; a bare numpy matrix-vector product
for the per-step cost, so the figure can be compared across noisy machines).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.recordings import write_recording  # noqa: E402

from services.cli.offline import fit_files  # noqa: E402
from shared.io.recording import load_signals  # noqa: E402
from shared.pipeline import PositionDecoder  # noqa: E402


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        a = write_recording(d, "a", 1, seconds=60.0)
        b = write_recording(d, "b", 2, seconds=60.0)
        c = write_recording(d, "c", 3, seconds=30.0)
        fits = []
        for _ in range(3):
            t0 = time.perf_counter()
            model = fit_files([a, b])
            fits.append(time.perf_counter() - t0)
        numerics = model.provenance["fit_seconds"]
        print(f"fit, two 60 s recordings at 2048 Hz, 32 ch (files read + resampled + fitted): "
              f"best {min(fits):.3f} s (target < 1 s); of which numerics {numerics:.3f} s")

        X = load_signals(c[0], "eeg", needed=model.channels).signals
        reps = 5
        t0 = time.perf_counter()
        for _ in range(reps):
            PositionDecoder(model).process(X)
        dt = (time.perf_counter() - t0) / reps
        print(f"batch decoding of 30 s: {dt * 1e3:.1f} ms = {30.0 / dt:,.0f}x real time (target >= 1,000x)")

        dec = PositionDecoder(model)
        for x in X[:1000]:
            dec.step(x)
        steps = np.empty(10_000)
        for k, x in enumerate(np.tile(X, (2, 1))[:10_000]):
            t0 = time.perf_counter_ns()
            dec.step(x)
            steps[k] = time.perf_counter_ns() - t0
        M = np.random.default_rng(0).standard_normal((32, 32))
        v = X[0]
        base = np.empty(10_000)
        for k in range(10_000):
            t0 = time.perf_counter_ns()
            M @ v
            base[k] = time.perf_counter_ns() - t0
        med, p99, bmed = np.median(steps) / 1e3, np.percentile(steps, 99) / 1e3, np.median(base) / 1e3
        print(f"one streaming step, full pipeline, 32 channels: median {med:.1f} us, p99 {p99:.1f} us "
              f"(target < 50 us median); = {med / bmed:.0f}x one 32x32 numpy mat-vec ({bmed:.2f} us); "
              f"{2000.0 / med:.0f}x inside the 2 ms sample period")


if __name__ == "__main__":
    main()
