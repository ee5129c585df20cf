"""Benchmark: pole accuracy of our N4SID over 20 random systems, against SIPPY and a plain LQ N4SID.

Issue 16, part 3.  Each system is drawn from a fixed seed (0..19 by default): a random stable
``n = 4`` system with two real poles in [0.80, 0.99] and a complex pair of radius [0.80, 0.95] at an
angle of [0.3, 1.2] rad, no two poles closer than 0.03 (the test system's are 0.99, 0.95 and
0.9 exp(+-0.6j)); a random orthogonal modal basis, ``B``, ``C`` standard normal, ``D`` half that;
``m = 6`` coloured (AR(1), pole 0.9) inputs, ``l = 3`` outputs, process and measurement noise
scaled to an output SNR of 10 dB (the noise model of ``bench_sysid.py`` and the tests; with
``--measurement-noise-only``, white measurement noise alone at the same SNR, the other reading of the
issue's "10 dB output noise"),
``N = 30,000``, block rows 20, one BLAS thread.  Every method is given the true order 4:

* ``ours``: :func:`shared.sysid.n4sid` as shipped (``weighting="auto"``, which is the predictor-based
  route on these noisy outputs: a VARX predictor removes the future inputs and outputs, canonical
  variates give the states, ``A`` and ``C`` come from state regressions; CVA when that predictor is
  too slow for its VARX, as with measurement noise only);
* ``ours, weighting='cva'``: the CVA-weighted ``Gamma_i`` with ``A`` from its shift invariance, the
  default before the predictor route;
* ``ours, weighting='moesp'``: the same with ``W1 = I``, which is the model before issue 16 (its
  ``A`` from eq. 23 equals the shift-invariance one exactly; see the module notes of ``shared.sysid``);
* ``plain LQ``: a textbook N4SID written here: Householder QR of the block Hankel matrix (its LQ),
  the unweighted oblique projection ``O_i = Y_f /_{U_f} [U_p; Y_p]`` (``W1 = W2 = I``), its SVD,
  ``A`` and ``C`` from the shift invariance of ``Gamma_i`` by least squares, ``B`` and ``D`` by least
  squares from ``Gamma_i^perp Y_f U_f^+ = Gamma_i^perp H_i``; no channel scaling;
* ``SIPPY 1.0.1`` N4SID (``SS_fixed_order=4, SS_f=20, SS_D_required=True``).

With ``--ml``, a fifth reference: the prediction-error fit of the innovation form started from ours
(all of ``A, B, C, D, K`` free, errors weighted by ours' innovation covariance, i.e. asymptotically
the maximum-likelihood estimate; ``scipy.optimize.least_squares``, about 10 s a system).  It is the
accuracy the data allow, to tell an estimator's own error from the draw's.

The pole error of a model is the largest distance between its poles and the true ones, matched one to
one (``scipy.optimize.linear_sum_assignment`` on ``|p_i - q_j|``).  Printed: one line per system with
every method's pole error; then per method the median and worst pole error over the systems (with the
seed of the worst) and the wall time (ours: per system the median of 5 runs; the others one run; all
after a warm-up), summed over the systems, and with ``--ml`` the median and worst distance of its
poles to the ML fit's; then the speed ratio SIPPY / ours, how often ours' own order rule (no order
given) picks 4 and how often its automatic weighting chose the predictor route, and the largest pole difference
between ours on its Gram route and ours forced onto Householder (``method='qr'``), which is the Gram
route's conditioning at work.

Targets (issue 16): ours' median pole error <= the plain LQ one's, ours' worst < 0.01, SIPPY's time /
ours >= 50.  Exit status 1 when one is missed.  Single draws decide the first two: on seeds 0..19 the
ML fit's own worst is 0.0135 (seed 12) and its median 0.0037, above the plain LQ's 0.0034; started
from the true system, the ML fit of seed 12 is off by 0.0134, 0.0076 and 0.0124 on three draws of
inputs and noise (the first this benchmark's), of seed 18 by 0.0062, 0.0074 and 0.0115.

Run: ``.venv/bin/python benchmarks/bench_sysid_accuracy.py [--systems 20] [--first-seed 0] [--ml]``
(needs the ``bench`` extra, ``pip install -e '.[bench]'``, for ``sippy-unipi``; about 2 minutes, 5
more with ``--ml``).
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy.signal as sps  # noqa: E402
from numpy.lib.stride_tricks import sliding_window_view  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from shared.sysid import n4sid  # noqa: E402

N_SAMPLES = 30_000
BLOCK_ROWS = 20
ORDER = 4
SNR_DB = 10.0
REPEAT = 5
REAL_POLES = (0.80, 0.99)
PAIR_RADIUS = (0.80, 0.95)
PAIR_ANGLE = (0.3, 1.2)
MIN_SEPARATION = 0.03
TARGET_WORST = 0.01
TARGET_SPEEDUP = 50.0


# ----------------------------------------------------------------------------------- data


def random_poles(rng: np.random.Generator) -> np.ndarray:
    """Two real poles and a complex pair in the ranges above, redrawn until no two are too close."""
    while True:
        radius, angle = rng.uniform(*PAIR_RADIUS), rng.uniform(*PAIR_ANGLE)
        pair = radius * np.exp(1j * angle)
        poles = np.array([pair, np.conj(pair), *rng.uniform(*REAL_POLES, size=2)])
        gaps = np.abs(poles[:, None] - poles[None, :]) + np.eye(4)
        if gaps.min() > MIN_SEPARATION:
            return poles


from bench_sysid import simulate  # noqa: E402  (the same modal simulation as issue 2's benchmark)


def random_system(seed: int, n_samples: int = N_SAMPLES, process_noise: float = 0.3) -> dict[str, np.ndarray]:
    """True poles and one recording ``u, y`` of the random system drawn from ``seed``.

    ``process_noise`` is the s.d. of ``w`` relative to the measurement noise's before the common gain
    (0.3 as in the tests; 0 gives white measurement noise only, ``--measurement-noise-only``).
    """
    rng = np.random.default_rng(seed)
    poles = random_poles(rng)
    modal = np.zeros((4, 4))
    r, t = abs(poles[0]), np.angle(poles[0])
    modal[:2, :2] = r * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    modal[2, 2], modal[3, 3] = poles[2].real, poles[3].real
    basis = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    a = basis @ modal @ basis.T
    b, c, d = rng.standard_normal((4, 6)), rng.standard_normal((3, 4)), 0.5 * rng.standard_normal((3, 6))
    u = sps.lfilter([1.0], [1.0, -0.9], rng.standard_normal((n_samples, 6)), axis=0)  # coloured inputs
    y0 = simulate(a, b, c, d, u)
    # Process noise through the system plus measurement noise, one gain for both (as in the tests).
    noise = simulate(a, np.zeros((4, 6)), c, np.zeros((3, 6)), u, process_noise * rng.standard_normal((n_samples, 4)))
    noise += rng.standard_normal((n_samples, 3))
    gain = np.sqrt(y0.var(axis=0).sum() / noise.var(axis=0).sum() / 10 ** (SNR_DB / 10))
    return {"poles": poles, "u": u, "y": y0 + gain * noise}


def pole_error(true: np.ndarray, estimated: np.ndarray) -> float:
    """Largest distance between matched poles (optimal one-to-one assignment)."""
    if estimated.shape != true.shape:
        return float("inf")
    cost = np.abs(true[:, None] - estimated[None, :])
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


# ----------------------------------------------------------------------------------- plain LQ N4SID


def plain_lq_n4sid(u: np.ndarray, y: np.ndarray, order: int, i: int) -> tuple[np.ndarray, ...]:
    """Textbook N4SID: LQ of the block Hankel matrix, oblique projection, SVD, shift invariance.

    Rows of ``H`` are ordered ``[U_f; U_p; Y_p; Y_f]`` so that, with ``H = L Q^T`` and blocks
    ``L = [[L11, 0, 0], [L21, L22, 0], [L31, L32, L33]]`` over ``[U_f; W_p; Y_f]``, ``W_p = [U_p; Y_p]``,
    the oblique projection of ``Y_f`` along ``U_f`` onto ``W_p`` is ``L32 L22^+ W_p`` (coefficients
    ``L32 L22^+ [L21, L22]`` on ``Q^T``).  Returns ``(A, B, C, D)``.
    """
    n_samples, m = u.shape
    l = y.shape[1]
    j = n_samples - 2 * i + 1

    def hankel_t(x: np.ndarray, first: int) -> np.ndarray:  # (j, i*channels): block rows first..first+i-1
        windows = sliding_window_view(x, i, axis=0)[first : first + j]  # (j, channels, i)
        return windows.transpose(0, 2, 1).reshape(j, -1)

    h_t = np.hstack([hankel_t(u, i), hankel_t(u, 0), hankel_t(y, 0), hankel_t(y, i)])
    lo = np.linalg.qr(h_t, mode="r").T / np.sqrt(j)
    mi, li, k0 = m * i, l * i, 2 * m * i + l * i
    l11, l21, l22 = lo[:mi, :mi], lo[mi:k0, :mi], lo[mi:k0, mi:k0]
    l31, l32 = lo[k0:, :mi], lo[k0:, mi:k0]
    oblique = l32 @ np.linalg.pinv(l22) @ np.hstack([l21, l22])
    u_svd, sv, _ = np.linalg.svd(oblique, full_matrices=False)
    gamma = u_svd[:, :order] * np.sqrt(sv[:order])
    a = np.linalg.lstsq(gamma[:-l], gamma[l:], rcond=None)[0]
    c = gamma[:l]
    # B, D: Gamma^perp Y_f U_f^+ = Gamma^perp H_i, block column k of H_i being [0; D; Gamma_{i-1-k} B].
    perp = u_svd[:, order:].T
    rhs = perp @ np.linalg.solve(l11.T, l31.T).T  # Gamma^perp L31 L11^{-1}
    design, target = [], []
    for k in range(i):
        below = perp[:, (k + 1) * l :] @ gamma[: li - (k + 1) * l]
        design.append(np.hstack([perp[:, k * l : (k + 1) * l], below]))
        target.append(rhs[:, k * m : (k + 1) * m])
    db = np.linalg.lstsq(np.vstack(design), np.vstack(target), rcond=None)[0]
    return a, db[l:], c, db[:l]


# ----------------------------------------------------------------------------------- ML reference


def _prediction_errors(a, b, c, d, k, u, y) -> np.ndarray | None:
    """``e_k = y_k - C x_k - D u_k`` of the steady-state predictor ``x+ = (A-KC) x + (B-KD) u + K y``."""
    lam, vec = np.linalg.eig(a - k @ c)
    if np.abs(lam).max() >= 1.0:
        return None
    drive = np.linalg.solve(vec, (u @ (b - k @ d).T + y @ k.T).T.astype(complex))
    for q, pole in enumerate(lam):
        drive[q] = sps.lfilter([0.0, 1.0], [1.0, -pole], drive[q])
    return y - (vec @ drive).real.T @ c.T - u @ d.T


def ml_poles(u: np.ndarray, y: np.ndarray, start) -> np.ndarray:
    """Poles of the prediction-error fit of the innovation form, started from the N4SID model ``start``.

    All of ``A, B, C, D, K`` are free (the state basis too: Levenberg-Marquardt copes with the flat
    directions); the errors are weighted by ``start``'s innovation covariance ``R``, so the criterion is
    asymptotically the Gaussian likelihood's.  Slow (about 10 s a system): ``--ml`` only.
    """
    import scipy.linalg as sla
    from scipy.optimize import least_squares

    su, sy = np.sqrt(np.mean(u * u, axis=0)), np.sqrt(np.mean(y * y, axis=0))
    un, yn = u / su, y / sy
    a, b, c, d = start.A, start.B * su, start.C / sy[:, None], start.D * su / sy[:, None]
    q, r, s = start.Q, start.R / np.outer(sy, sy), start.S / sy
    p = sla.solve_discrete_are(a.T, c.T, q, r, s=s)
    k = (a @ p @ c.T + s) @ np.linalg.inv(c @ p @ c.T + r)
    whiten = np.linalg.inv(np.linalg.cholesky(c @ p @ c.T + r))
    shapes = [x.shape for x in (a, b, c, d, k)]
    sizes = np.cumsum([0] + [int(np.prod(sh)) for sh in shapes])

    def unpack(theta):
        return [theta[sizes[z] : sizes[z + 1]].reshape(sh) for z, sh in enumerate(shapes)]

    def residuals(theta):
        e = _prediction_errors(*unpack(theta), un, yn)
        return np.full(yn.size, 1e3) if e is None else (e @ whiten.T).ravel()

    theta0 = np.concatenate([x.ravel() for x in (a, b, c, d, k)])
    fit = least_squares(residuals, theta0, method="lm", x_scale="jac")
    return np.linalg.eigvals(unpack(fit.x)[0])


# ----------------------------------------------------------------------------------- the run


def _timed(fit, repeat: int = 1):
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fit()
        times.append(time.perf_counter() - t0)
    return result, float(np.median(times))


def run(seeds: list[int], ml: bool = False, process_noise: float = 0.3) -> tuple[dict[str, dict], dict[str, float | int]]:
    from sippy_unipi import system_identification

    def sippy(u, y):
        with contextlib.redirect_stdout(io.StringIO()):  # it prints on stability forcing and the like
            return system_identification(y, u, "N4SID", SS_fixed_order=ORDER, SS_f=BLOCK_ROWS, SS_D_required=True).A

    methods = {
        "ours": (lambda u, y: n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS).A, REPEAT),
        "ours_cva": (lambda u, y: n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS, weighting="cva").A, REPEAT),
        "ours_moesp": (lambda u, y: n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS, weighting="moesp").A, REPEAT),
        "plain": (lambda u, y: plain_lq_n4sid(u, y, ORDER, BLOCK_ROWS)[0], 1),
        "sippy": (sippy, 1),
    }
    warm = random_system(seeds[0], n_samples=5000)
    for fit, _ in methods.values():
        fit(warm["u"], warm["y"])
    rows = {name: {"errors": [], "seconds": [], "to_ml": []} for name in methods}
    if ml:
        rows["ml"] = {"errors": [], "seconds": [], "to_ml": []}
    order_hits, predictor_hits, route_gap = 0, 0, 0.0
    for seed in seeds:
        data = random_system(seed, process_noise=process_noise)
        u, y = data["u"], data["y"]
        poles = {}
        for name, (fit, repeat) in methods.items():
            a, seconds = _timed(lambda: fit(u, y), repeat)
            poles[name] = np.linalg.eigvals(a)
            rows[name]["errors"].append(pole_error(data["poles"], poles[name]))
            rows[name]["seconds"].append(seconds)
        if ml:
            best, seconds = _timed(lambda: ml_poles(u, y, n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS)))
            rows["ml"]["errors"].append(pole_error(data["poles"], best))
            rows["ml"]["seconds"].append(seconds)
            for name in methods:
                rows[name]["to_ml"].append(pole_error(best, poles[name]))
        default = n4sid(u, y, block_rows=BLOCK_ROWS)
        order_hits += default.order == ORDER
        predictor_hits += default.weighting == "predictor"
        gram = np.sort_complex(np.linalg.eigvals(n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS, method="gram").A))
        qr = np.sort_complex(np.linalg.eigvals(n4sid(u, y, order=ORDER, block_rows=BLOCK_ROWS, method="qr").A))
        route_gap = max(route_gap, float(np.abs(gram - qr).max()))
        print(f"  seed {seed:3d}: pole error " + ", ".join(f"{name} {row['errors'][-1]:.4f}" for name, row in rows.items()),
              flush=True)
    extra = {"order_hits": order_hits, "predictor_hits": predictor_hits, "route_gap": route_gap}
    return rows, extra


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", type=int, default=20, help="number of random systems")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first system (then +1, +2, ...)")
    parser.add_argument("--ml", action="store_true", help="add the prediction-error (ML) fit as a reference (slow)")
    parser.add_argument("--measurement-noise-only", action="store_true",
                        help="white measurement noise only (no process noise), the other reading of '10 dB output noise'")
    args = parser.parse_args(argv)
    process_noise = 0.0 if args.measurement_noise_only else 0.3
    seeds = list(range(args.first_seed, args.first_seed + args.systems))
    print(f"N4SID pole accuracy: {len(seeds)} random systems (seeds {seeds[0]}..{seeds[-1]}), n=4, m=6, l=3, "
          f"N={N_SAMPLES:,}, block rows {BLOCK_ROWS}, AR(1) inputs (pole 0.9), output SNR {SNR_DB:.0f} dB "
          f"({'measurement noise only' if process_noise == 0 else 'process and measurement noise'}), "
          "order 4 given, one BLAS thread")
    rows, extra = run(seeds, ml=args.ml, process_noise=process_noise)
    names = {"ours": "ours, n4sid (default)", "ours_cva": "ours, weighting='cva' (before)",
             "ours_moesp": "ours, weighting='moesp' (issue 16 start)",
             "plain": "plain LQ N4SID (textbook)", "sippy": "SIPPY 1.0.1 N4SID", "ml": "ML (prediction error)"}
    to_ml = f" {'to ML: median':>14s} {'worst':>7s}" if args.ml else ""
    print(f"\n  {'':40s} {'median pole err':>16s} {'worst pole err':>15s} {'(seed)':>7s} {'time [s]':>9s}{to_ml}")
    for name, row in rows.items():
        errors = np.array(row["errors"])
        worst = int(np.argmax(errors))
        gap = (f" {np.median(row['to_ml']):14.4f} {np.max(row['to_ml']):7.4f}" if row["to_ml"] else "")
        print(f"  {names[name]:40s} {np.median(errors):16.4f} {errors[worst]:15.4f} {seeds[worst]:7d} "
              f"{np.sum(row['seconds']):9.2f}{gap}")
    ratio = np.sum(rows["sippy"]["seconds"]) / np.sum(rows["ours"]["seconds"])
    print(f"  speed ratio SIPPY / ours: {ratio:.0f}x  (plain LQ / ours: "
          f"{np.sum(rows['plain']['seconds']) / np.sum(rows['ours']['seconds']):.0f}x)")
    print(f"  ours' order rule (no order given) picks 4 on {extra['order_hits']} of {len(seeds)} systems; its "
          f"weighting='auto' chose the predictor route on {extra['predictor_hits']}")
    print(f"  largest pole difference, ours on the Gram route vs Householder: {extra['route_gap']:.1e}")
    failures = []
    ours, plain = np.median(rows["ours"]["errors"]), np.median(rows["plain"]["errors"])
    if ours > plain:
        failures.append(f"median pole error {ours:.4f} > plain LQ's {plain:.4f}")
    worst = max(rows["ours"]["errors"])
    if not worst < TARGET_WORST:
        failures.append(f"worst pole error {worst:.4f} >= {TARGET_WORST}")
    if ratio < TARGET_SPEEDUP:
        failures.append(f"speed ratio {ratio:.0f}x < {TARGET_SPEEDUP:.0f}x")
    print("\ntargets: " + ("all met" if not failures else "MISSED: " + "; ".join(failures)))
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
