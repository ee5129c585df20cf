"""Benchmark of the robot side: controller step, simulator speed, paced closed loop (issue 4).

Prints figures, each against a baseline measured in the same run:

1. One ``ArmController.step`` (Pinocchio FK + Jacobian, damped pseudo-inverse, null-space term of
   eq. 25, limits) against a naive numpy version of the same work (Pinocchio FK + Jacobian and
   :func:`shared.robot.controller.eq25_reference`, limits with numpy), both replaying the states and
   targets of a closed-loop figure-eight.  Target: under 10 us median.
2. The simulator stepped unpaced: simulated seconds per wall second.  Target: at least 20x real time.
3. The closed loop (controller + simulator) paced at 500 Hz: lateness of each period's start past its
   deadline, first under ordinary scheduling (the baseline), then under SCHED_FIFO when the process
   may have it (root or CAP_SYS_NICE).  Target: p99 under 1 ms.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_robot.py`` (``make bench`` runs all benchmarks).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pinocchio as pin

from shared.realtime import leave_fifo, request_realtime_priority
from shared.robot.controller import ArmController, eq25_reference
from shared.robot.model import Kinematics, load_joint_limits
from shared.robot.simulator import Simulator
from shared.robot.tracking import run_closed_loop


def bench_controller(n: int) -> dict[str, float]:
    # Realistic inputs: the states and targets of a closed-loop figure-eight, replayed step by step.
    run = run_closed_loop("figure8", n * 0.002)
    targets, qs, qdots, times = run.desired, run.q, run.qdot, run.times
    ctrl = ArmController()
    limits = load_joint_limits()
    kin = Kinematics()
    cfg = ctrl.config
    k1 = np.asarray(cfg.k1)
    k2 = np.asarray(cfg.k2)
    q_ref = np.asarray(cfg.q_ref)
    period = cfg.period
    model, data, fid = kin.model, kin.data, kin.frame_id
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    prev = np.zeros(7)
    last_target = targets[0]

    def naive(target: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The same step written plainly with numpy (no braking curve: it only adds to its time)."""
        nonlocal prev, last_target
        jac = pin.computeFrameJacobian(model, data, q, fid, lwa)[:3, :4]
        z = data.oMf[fid].translation
        vel = (target - last_target) / period
        last_target = target
        task = eq25_reference(jac, z, target, q, q_ref, k1, k2, vel)
        cmd = np.concatenate([task, cfg.wrist_gain * (q_ref[4:] - q[4:])])
        peak = np.max(np.abs(cmd) / limits.velocity)
        if peak > 1.0:
            cmd = cmd / peak
        delta = cmd - prev
        peak = np.max(np.abs(delta) / (limits.acceleration * period))
        if peak > 1.0:
            cmd = prev + delta / peak
        cmd = np.clip(cmd, (limits.lower - q) / period, (limits.upper - q) / period)
        prev = cmd
        return cmd

    perf = time.perf_counter_ns
    fast_ns = np.empty(n, dtype=np.int64)
    naive_ns = np.empty(n, dtype=np.int64)
    # Alternate blocks of 500 steps between the two, so machine noise hits both alike while each
    # block runs warm in the caches the way a real control loop would.
    block = 500
    for start in range(0, n, block):
        stop = min(n, start + block)
        for k in range(start, stop):
            t0 = perf()
            ctrl.step(targets[k], qs[k], qdots[k], times[k])
            fast_ns[k] = perf() - t0
        for k in range(start, stop):
            t0 = perf()
            naive(targets[k], qs[k])
            naive_ns[k] = perf() - t0
    # Cold: as in a paced 500 Hz loop, each step after a 1.7 ms pause (caches and predictors then hold
    # other work; on this 2-core VM that alone doubles a step's time).  Both versions alike.
    n_cold = min(n, 1000)
    cold_fast = np.empty(n_cold, dtype=np.int64)
    cold_naive = np.empty(n_cold, dtype=np.int64)
    ctrl.reset()
    for k in range(n_cold):
        time.sleep(0.0017)
        t0 = perf()
        ctrl.step(targets[k], qs[k], qdots[k], times[k])
        cold_fast[k] = perf() - t0
        time.sleep(0.0017)
        t0 = perf()
        naive(targets[k], qs[k])
        cold_naive[k] = perf() - t0
    warm = n // 10
    fast_us = fast_ns[warm:] / 1000.0
    naive_us = naive_ns[warm:] / 1000.0
    return {
        "controller_step_median_us": float(np.median(fast_us)),
        "controller_step_p99_us": float(np.percentile(fast_us, 99)),
        "naive_numpy_step_median_us": float(np.median(naive_us)),
        "speedup_vs_naive": float(np.median(naive_us) / np.median(fast_us)),
        "cold_controller_step_median_us": float(np.median(cold_fast) / 1000.0),
        "cold_naive_numpy_step_median_us": float(np.median(cold_naive) / 1000.0),
    }


def bench_simulator(seconds: float) -> dict[str, float]:
    sim = Simulator()
    n = int(round(seconds / sim.control_period))
    command = np.array([0.1, -0.05, 0.1, 0.05, 0.0, 0.0, 0.0])
    sim.reset()
    t0 = time.perf_counter()
    for k in range(n):
        sim.step(command if (k // 250) % 2 == 0 else -command)
    wall = time.perf_counter() - t0
    return {
        "simulated_s": seconds,
        "simulator_wall_s": wall,
        "simulator_x_real_time": seconds / wall,
        "simulator_step_us": wall / n * 1e6,
    }


def _paced_figures(seconds: float) -> dict[str, float]:
    t0 = time.perf_counter()
    paced = run_closed_loop("figure8", seconds, paced=True)
    wall = time.perf_counter() - t0
    late_ms = paced.lateness[1:] * 1000.0
    # Deadlines are period-spaced, so an interval's deviation from 2 ms is the change in lateness.
    interval_ms = np.abs(np.diff(paced.lateness)) * 1000.0
    return {
        "rate_hz": len(paced.times) / wall,
        "lateness_median_ms": float(np.median(late_ms)),
        "lateness_p99_ms": float(np.percentile(late_ms, 99)),
        "lateness_max_ms": float(late_ms.max()),
        "interval_jitter_p99_ms": float(np.percentile(interval_ms, 99)),
        "rmse_mm": paced.rmse_mm,
    }


def bench_paced(seconds: float) -> dict[str, object]:
    """The paced loop under ordinary scheduling (baseline), then under SCHED_FIFO if granted."""
    unpaced = run_closed_loop("figure8", seconds)
    figures: dict[str, object] = {"paced_seconds": seconds, "unpaced_rmse_mm": unpaced.rmse_mm}
    figures["paced_normal"] = _paced_figures(seconds)
    granted = request_realtime_priority()
    figures["realtime_priority"] = granted
    if granted:
        figures["paced_fifo"] = _paced_figures(seconds)
        leave_fifo()
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="controller steps to time")
    parser.add_argument("--sim-seconds", type=float, default=20.0, help="simulated seconds, unpaced")
    parser.add_argument("--paced-seconds", type=float, default=10.0, help="seconds of the paced loop")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    figures: dict[str, object] = {}
    figures.update(bench_controller(args.steps))
    figures.update(bench_simulator(args.sim_seconds))
    figures.update(bench_paced(args.paced_seconds))
    if args.json:
        print(json.dumps(figures))
        return 0
    print("robot benchmark (issue 4)")
    print(
        f"  controller step      median {figures['controller_step_median_us']:6.2f} us   "
        f"p99 {figures['controller_step_p99_us']:6.2f} us   (target < 10 us median)"
    )
    print(
        f"  naive numpy step     median {figures['naive_numpy_step_median_us']:6.2f} us   "
        f"-> controller is {figures['speedup_vs_naive']:.1f}x faster"
    )
    print(
        f"  cold (after 1.7 ms)  median {figures['cold_controller_step_median_us']:6.2f} us   "
        f"naive {figures['cold_naive_numpy_step_median_us']:6.2f} us   -> "
        f"{figures['cold_naive_numpy_step_median_us'] / figures['cold_controller_step_median_us']:.1f}x"
    )
    print(
        f"  simulator unpaced    {figures['simulator_x_real_time']:6.1f}x real time "
        f"({figures['simulator_step_us']:.1f} us per 2 ms period)   (target >= 20x)"
    )
    for key, label in (("paced_normal", "normal scheduling"), ("paced_fifo", "SCHED_FIFO")):
        if key not in figures:
            print(f"  paced loop 500 Hz    {label}: not granted (needs root or CAP_SYS_NICE)")
            continue
        p = figures[key]
        print(
            f"  paced loop 500 Hz    {label:17s} {p['rate_hz']:6.1f} Hz; lateness median "
            f"{p['lateness_median_ms']:.3f} ms, p99 {p['lateness_p99_ms']:.3f} ms, max "
            f"{p['lateness_max_ms']:.3f} ms; interval jitter p99 {p['interval_jitter_p99_ms']:.3f} ms; "
            f"RMSE {p['rmse_mm']:.3f} mm"
        )
    print(f"  (target p99 < 1 ms; unpaced RMSE {figures['unpaced_rmse_mm']:.3f} mm)")
    best = figures.get("paced_fifo", figures["paced_normal"])
    ok = (
        figures["controller_step_median_us"] < 10.0
        and figures["simulator_x_real_time"] >= 20.0
        and best["lateness_p99_ms"] < 1.0
    )
    print("  all targets met" if ok else "  TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
