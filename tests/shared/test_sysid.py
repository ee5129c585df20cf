"""Tests of the N4SID identification, Section II-C of the paper (eqs. 10-24).

The reference data are simulated from a known stable system (n=4, m=6, l=3): poles 0.99, 0.95 and a
complex pair at radius 0.9, coloured (AR(1)) inputs, process and measurement noise scaled to an output
SNR of 10 dB.  The system is simulated mode by mode (complex first-order recursions through
``scipy.signal.lfilter``), independently of the code under test.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.signal as sps
from scipy.optimize import linear_sum_assignment

from shared.sysid import N4SIDResult, minimum_samples, n4sid, reflect_unstable_poles, select_order

N_SAMPLES = 30_000
TRUE_POLES = np.array([0.99, 0.95, 0.9 * np.exp(0.6j), 0.9 * np.exp(-0.6j)])


def _true_system(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    modal = np.zeros((4, 4))
    modal[0, 0], modal[1, 1] = 0.99, 0.95
    rot = np.array([[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]])
    modal[2:, 2:] = 0.9 * rot
    basis = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    a = basis @ modal @ basis.T
    b = rng.standard_normal((4, 6))
    c = rng.standard_normal((3, 4))
    d = 0.5 * rng.standard_normal((3, 6))
    return a, b, c, d


def simulate(a, b, c, d, u, w=None):
    """``y`` of ``x+ = A x + B u + w, y = C x + D u`` from ``x_0 = 0``, one eigen-mode at a time."""
    lam, vec = np.linalg.eig(a)
    drive = u @ b.T if w is None else u @ b.T + w
    modes = np.linalg.solve(vec, drive.T.astype(complex))
    for k, pole in enumerate(lam):
        modes[k] = sps.lfilter([0.0, 1.0], [1.0, -pole], modes[k])
    return (vec @ modes).real.T @ c.T + u @ d.T


def vaf(reference: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Variance accounted for, per output channel."""
    return 1.0 - np.var(reference - estimate, axis=0) / np.var(reference, axis=0)


def pole_error(true: np.ndarray, estimated: np.ndarray) -> float:
    """Largest distance between matched poles (optimal one-to-one assignment)."""
    cost = np.abs(true[:, None] - estimated[None, :])
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


class Experiment:
    """One simulated recording with its truth."""

    def __init__(self, seed: int, n_samples: int = N_SAMPLES, snr_db: float = 10.0, feedthrough=True):
        rng = np.random.default_rng(seed)
        self.a, self.b, self.c, self.d = _true_system(rng)
        if not feedthrough:
            self.d = np.zeros_like(self.d)
        self.u = sps.lfilter([1.0], [1.0, -0.9], rng.standard_normal((n_samples, 6)), axis=0)
        self.y0 = simulate(self.a, self.b, self.c, self.d, self.u)  # noise-free output
        w = 0.3 * rng.standard_normal((n_samples, 4))
        v = rng.standard_normal((n_samples, 3))
        noise = simulate(self.a, np.zeros((4, 6)), self.c, np.zeros((3, 6)), self.u, w) + v
        # One factor for w and v keeps the noise a state-space model with the same (A, C).
        gain = np.sqrt(self.y0.var(axis=0).sum() / noise.var(axis=0).sum() / 10 ** (snr_db / 10))
        self.y = self.y0 + gain * noise
        self.q_true = (0.3 * gain) ** 2 * np.eye(4)
        self.r_true = gain**2 * np.eye(3)


@pytest.fixture(scope="module")
def experiment() -> Experiment:
    return Experiment(seed=20240501)


@pytest.fixture(scope="module")
def model(experiment: Experiment) -> N4SIDResult:
    return n4sid(experiment.u, experiment.y)


# ----------------------------------------------------------------------------------- accuracy


def test_snr_of_the_reference_data_is_10_db(experiment: Experiment) -> None:
    noise = experiment.y - experiment.y0
    snr = 10 * np.log10(experiment.y0.var(axis=0).sum() / noise.var(axis=0).sum())
    assert snr == pytest.approx(10.0, abs=1e-9)


def test_order_selection_picks_four(model: N4SIDResult) -> None:
    assert model.order == 4
    assert select_order(model.singular_values) == 4


def test_poles_within_1e_2(model: N4SIDResult) -> None:
    assert pole_error(TRUE_POLES, np.linalg.eigvals(model.A)) < 1e-2


def _random_system(seed: int, draw: int = 0, process_noise: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True poles, ``u`` and ``y`` of system ``seed`` of ``benchmarks/bench_sysid_accuracy.py``.

    Two real poles in [0.80, 0.99] and a complex pair of radius [0.80, 0.95] at [0.3, 1.2] rad, no two
    closer than 0.03, in a random orthogonal basis; the inputs and the noise of :class:`Experiment`.
    ``draw`` 0 is the benchmark's recording; other draws keep the system and redraw inputs and noise.
    ``process_noise=0`` leaves white measurement noise only (the benchmark's ``--measurement-noise-only``).
    """
    rng = np.random.default_rng(seed)
    while True:
        pair = rng.uniform(0.80, 0.95) * np.exp(1j * rng.uniform(0.3, 1.2))
        poles = np.array([pair, np.conj(pair), *rng.uniform(0.80, 0.99, size=2)])
        if (np.abs(poles[:, None] - poles[None, :]) + np.eye(4)).min() > 0.03:
            break
    modal = np.zeros((4, 4))
    r, t = abs(pair), np.angle(pair)
    modal[:2, :2] = r * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    modal[2, 2], modal[3, 3] = poles[2].real, poles[3].real
    basis = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    a = basis @ modal @ basis.T
    b, c, d = rng.standard_normal((4, 6)), rng.standard_normal((3, 4)), 0.5 * rng.standard_normal((3, 6))
    if draw:
        rng = np.random.default_rng([seed, draw])
    u = sps.lfilter([1.0], [1.0, -0.9], rng.standard_normal((N_SAMPLES, 6)), axis=0)
    y0 = simulate(a, b, c, d, u)
    noise = simulate(a, np.zeros((4, 6)), c, np.zeros((3, 6)), u, process_noise * rng.standard_normal((N_SAMPLES, 4)))
    noise += rng.standard_normal((N_SAMPLES, 3))
    gain = np.sqrt(y0.var(axis=0).sum() / noise.var(axis=0).sum() / 10.0)
    return poles, u, y0 + gain * noise


def test_poles_within_1e_2_on_a_second_random_system() -> None:
    # Issue 16, part 3: a complex pair (radius 0.85) that the outputs show weakly next to a dominant
    # slow pole (0.968).  Ranking the projection's directions by energy (W1 = I, weighting="moesp",
    # the model before issue 16) put this pair 0.49 off here (a textbook N4SID: 0.63, SIPPY: 0.46);
    # the CVA weighting finds it within 0.0065, the predictor route (the default) within 0.0087.
    poles, u, y = _random_system(261)
    result = n4sid(u, y, order=4)
    assert result.weighting == "predictor"  # noisy outputs: the automatic choice
    assert pole_error(poles, np.linalg.eigvals(result.A)) < 1e-2
    cva = n4sid(u, y, order=4, weighting="cva")
    assert pole_error(poles, np.linalg.eigvals(cva.A)) < 1e-2


def test_predictor_route_on_three_draws_of_a_third_random_system() -> None:
    # System 13 of the accuracy benchmark, its recording and two more draws of inputs and noise: the
    # predictor route's worst pole error is 0.0035 (CVA's 0.0105, W1 = I's 0.0107, the benchmark's
    # textbook N4SID's 0.0116).  Removing the future inputs by the VARX predictor instead of projecting
    # them out keeps the part of the state that coloured inputs share with their own future.
    errors = []
    for draw in range(3):
        poles, u, y = _random_system(13, draw)
        result = n4sid(u, y, order=4)
        assert result.weighting == "predictor"
        errors.append(pole_error(poles, np.linalg.eigvals(result.A)))
    assert max(errors) < 5e-3


def test_automatic_weighting_falls_back_to_cva_on_a_slow_predictor() -> None:
    # White measurement noise only: the Kalman gain is small, the predictor A - KC nearly as slow as A
    # and the VARX of the predictor route biased (|eig|^25 = 0.047 on system 12).  Its poles were 0.025
    # off here, CVA's 0.0066; the automatic choice sees the slow predictor and takes CVA.
    poles, u, y = _random_system(12, process_noise=0.0)
    result = n4sid(u, y, order=4)
    assert result.weighting == "cva"
    assert pole_error(poles, np.linalg.eigvals(result.A)) < 1e-2
    forced = n4sid(u, y, order=4, weighting="predictor")
    assert forced.weighting == "predictor"


def test_automatic_weighting_keeps_w1_identity_on_deterministic_outputs(experiment: Experiment) -> None:
    # CVA needs outputs noisy in every direction; noise-free (or low-passed) outputs get W1 = I.
    e = experiment
    assert n4sid(e.u[:8000], e.y[:8000]).weighting == "predictor"
    exact = n4sid(e.u[:8000], e.y0[:8000], order=4)
    assert exact.weighting == "moesp"
    # Forced, CVA's floored weight and the predictor route still find the noise-free system.
    for weighting in ("cva", "predictor"):
        forced = n4sid(e.u[:8000], e.y0[:8000], order=4, weighting=weighting)
        assert forced.weighting == weighting
        assert pole_error(TRUE_POLES, np.linalg.eigvals(forced.A)) < 1e-8


def test_moesp_weighting_is_eq_23_with_w1_identity(experiment: Experiment) -> None:
    # With W1 = I, A and C from the shift invariance of Gamma_i equal eq. 23's H_11 and H_21
    # (module notes, step 5): recompute eq. 23 from the L factor and compare.
    from shared.sysid import _hankel_order, _r_from_qr

    u, y = experiment.u[:8000], experiment.y[:8000]
    i, m, l, n = 20, 6, 3, 4
    z = np.hstack([u / np.sqrt(np.mean(u * u, axis=0)), y / np.sqrt(np.mean(y * y, axis=0))])
    lo = _r_from_qr(z, 2 * i, _hankel_order(m, l, i)).T
    mi, k0 = m * i, 2 * m * i + l * i
    z_i, z_ip1 = lo[k0:].copy(), lo[k0 + l :].copy()
    z_i[:, k0:] = 0.0
    z_ip1[:, k0 + l :] = 0.0
    u_svd, sv, _ = np.linalg.svd(lo[k0:, mi:k0], full_matrices=False)
    gamma = u_svd[:, :n] * np.sqrt(sv[:n])
    states = np.linalg.pinv(gamma) @ z_i
    lhs = np.vstack([np.linalg.pinv(gamma[:-l]) @ z_ip1, lo[k0 : k0 + l]])
    theta = np.linalg.lstsq(np.vstack([states, lo[:mi]]).T, lhs.T, rcond=None)[0].T
    eq23 = np.sort_complex(np.linalg.eigvals(theta[:n, :n]))
    moesp = n4sid(u, y, order=n, method="qr", weighting="moesp")
    assert moesp.weighting == "moesp"
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(moesp.A)), eq23, atol=1e-9)


def test_simulated_output_matches_noise_free_output(experiment: Experiment, model: N4SIDResult) -> None:
    y_hat = simulate(model.A, model.B, model.C, model.D, experiment.u)
    assert np.all(vaf(experiment.y0, y_hat) >= 0.99)


def test_noise_covariances_match_the_innovation_model(experiment: Experiment, model: N4SIDResult) -> None:
    # eq. 24 estimates the forward innovation form: R is the innovation covariance C P C^T + R_v,
    # Q = K Re K^T and S = K Re in the model's own state basis (compared through C, basis-free).
    e = experiment
    p = sla.solve_discrete_are(e.a.T, e.c.T, e.q_true, e.r_true)
    innov = e.c @ p @ e.c.T + e.r_true
    gain = e.a @ p @ e.c.T @ np.linalg.inv(innov)

    def rel(x, ref):
        return np.linalg.norm(x - ref) / np.linalg.norm(ref)

    assert rel(model.R, innov) < 0.05
    assert rel(model.C @ model.Q @ model.C.T, e.c @ gain @ innov @ gain.T @ e.c.T) < 0.10
    assert rel(model.C @ model.S, e.c @ gain @ innov) < 0.10


def test_noise_free_data_are_identified_exactly() -> None:
    e = Experiment(seed=7, n_samples=4000)
    result = n4sid(e.u, e.y0)
    assert result.order == 4
    # Noise-free block Hankel matrices are rank deficient: the Gram route must hand over to the QR.
    assert result.method == "qr"
    assert pole_error(TRUE_POLES, np.linalg.eigvals(result.A)) < 1e-8
    np.testing.assert_allclose(result.D, e.d, atol=1e-8)
    np.testing.assert_allclose(simulate(result.A, result.B, result.C, result.D, e.u), e.y0, atol=1e-7)
    assert np.abs(result.R).max() < 1e-12


def test_without_feedthrough_d_is_zero() -> None:
    e = Experiment(seed=11, feedthrough=False)
    result = n4sid(e.u, e.y, order=4, feedthrough=False)
    assert np.all(result.D == 0.0)
    assert pole_error(TRUE_POLES, np.linalg.eigvals(result.A)) < 1e-2
    assert np.all(vaf(e.y0, simulate(result.A, result.B, result.C, result.D, e.u)) >= 0.99)


def test_units_do_not_change_the_model(experiment: Experiment, model: N4SIDResult) -> None:
    gu, gy = np.array([1e-3, 1, 2, 3, 1e3, 5]), np.array([1e4, 1.0, 1e-2])
    scaled = n4sid(experiment.u * gu, experiment.y * gy)
    assert scaled.order == model.order
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(scaled.A)),
                               np.sort_complex(np.linalg.eigvals(model.A)), atol=1e-9)
    np.testing.assert_allclose(scaled.D, gy[:, None] * model.D / gu, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(scaled.R, np.outer(gy, gy) * model.R, rtol=1e-7)


# ----------------------------------------------------------------------------------- structure


def test_shapes_dtypes_and_attributes(model: N4SIDResult) -> None:
    shapes = {"A": (4, 4), "B": (4, 6), "C": (3, 4), "D": (3, 6), "Q": (4, 4), "R": (3, 3), "S": (4, 3)}
    for name, shape in shapes.items():
        value = getattr(model, name)
        assert value.shape == shape, name
        assert value.dtype == np.float64, name
        assert not value.flags.writeable, name
    assert model.block_rows == 20
    assert model.singular_values.shape == (3 * 20,)
    assert np.all(np.diff(model.singular_values) <= 0.0)
    with pytest.raises(AttributeError):
        model.order = 3  # type: ignore[misc]


def test_noise_covariances_are_symmetric_psd(model: N4SIDResult) -> None:
    np.testing.assert_array_equal(model.Q, model.Q.T)
    np.testing.assert_array_equal(model.R, model.R.T)
    joint = np.block([[model.Q, model.S], [model.S.T, model.R]])
    eig = np.linalg.eigvalsh(joint)
    assert eig.min() >= -1e-12 * eig.max()
    assert np.linalg.eigvalsh(model.R).min() > 0.0


def test_requested_order_and_block_rows_are_used(experiment: Experiment) -> None:
    result = n4sid(experiment.u, experiment.y, order=3, block_rows=10)
    assert (result.order, result.block_rows) == (3, 10)
    assert result.A.shape == (3, 3) and result.S.shape == (3, 3)
    assert result.singular_values.shape == (30,)


def test_deterministic(experiment: Experiment, model: N4SIDResult) -> None:
    again = n4sid(experiment.u, experiment.y)
    for name in ("A", "B", "C", "D", "Q", "R", "S", "singular_values"):
        np.testing.assert_array_equal(getattr(again, name), getattr(model, name))


def test_gram_and_householder_routes_agree(experiment: Experiment) -> None:
    gram = n4sid(experiment.u[:8000], experiment.y[:8000], method="gram")
    qr = n4sid(experiment.u[:8000], experiment.y[:8000], method="qr")
    assert (gram.method, qr.method) == ("gram", "qr")
    np.testing.assert_allclose(gram.singular_values, qr.singular_values, rtol=1e-9)
    for name in ("A", "B", "C", "D", "Q", "R", "S"):
        ref = getattr(qr, name)
        assert np.abs(getattr(gram, name) - ref).max() <= 1e-8 * np.abs(ref).max(), name


def test_rank_deficient_inputs_fall_back_to_householder() -> None:
    e = Experiment(seed=3)
    u = e.u.copy()
    u[:, 5] = u[:, 4]  # two identical inputs: the Gram matrix is singular
    y0 = simulate(e.a, e.b, e.c, e.d, u)
    y = y0 + 0.3 * y0.std(axis=0) * np.random.default_rng(5).standard_normal(y0.shape)
    with pytest.raises(ValueError, match="Gram matrix"):
        n4sid(u, y, method="gram")
    result = n4sid(u, y)
    assert result.method == "qr"
    assert result.order == 4
    assert pole_error(TRUE_POLES, np.linalg.eigvals(result.A)) < 1e-2
    assert np.all(vaf(y0, simulate(result.A, result.B, result.C, result.D, u)) >= 0.99)


def test_unstable_estimate_is_reflected_inside_the_unit_circle() -> None:
    rng = np.random.default_rng(3)
    a = np.array([[1.003, 0.2], [0.0, 0.5]])
    b, c = rng.standard_normal((2, 2)), rng.standard_normal((2, 2))
    u = rng.standard_normal((2000, 2))
    y = simulate(a, b, c, np.zeros((2, 2)), u)
    y += 0.05 * y.std(axis=0) * rng.standard_normal(y.shape)
    raw = n4sid(u, y, order=2, block_rows=10, stabilize=False)
    fixed = n4sid(u, y, order=2, block_rows=10)
    raw_poles = np.linalg.eigvals(raw.A)
    unstable = raw_poles[np.argmax(np.abs(raw_poles))]
    assert raw.reflected_poles == 0 and abs(unstable - 1.003) < 1e-3
    assert fixed.reflected_poles == 1
    fixed_poles = np.linalg.eigvals(fixed.A)
    assert np.abs(fixed_poles).max() < 1.0
    np.testing.assert_allclose(np.sort(fixed_poles.real), np.sort([1 / unstable.real, raw_poles[
        np.argmin(np.abs(raw_poles))].real]), rtol=1e-9)


def test_reflect_unstable_poles_maps_lambda_to_inverse_conjugate() -> None:
    rng = np.random.default_rng(0)
    block = np.zeros((5, 5))
    block[0, 0], block[1, 1], block[2, 2] = -1.5, 0.4, 0.8
    block[3:, 3:] = 1.25 * np.array([[np.cos(1.0), -np.sin(1.0)], [np.sin(1.0), np.cos(1.0)]])
    basis = rng.standard_normal((5, 5))
    a = basis @ block @ np.linalg.inv(basis)
    stable, count = reflect_unstable_poles(a)
    assert count == 3
    expected = [-1 / 1.5, 0.4, 0.8, np.exp(1j) / 1.25, np.exp(-1j) / 1.25]
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(stable)), np.sort_complex(expected),
                               atol=1e-9)
    untouched, none = reflect_unstable_poles(stable)
    assert none == 0
    np.testing.assert_array_equal(untouched, stable)


# ----------------------------------------------------------------------------------- order rules


def test_order_rules_on_a_dominant_first_singular_value() -> None:
    # A slow pole makes s1/s2 the largest ratio: the classic gap rule stops at 1, the floor rule at 4.
    floor = np.geomspace(0.05, 0.01, 56)
    s = np.concatenate([[7.0, 0.55, 0.45, 0.37], floor])
    assert select_order(s, rule="gap") == 1
    assert select_order(s) == 4
    assert select_order(s, rule="midpoint") == 4
    # Bounds restrict the search (a prior on n), they do not clip an unrestricted choice.
    assert select_order(s, max_order=2) == 1
    assert select_order(s, rule="gap", min_order=2, max_order=6) == 4
    assert select_order(s, min_order=2, max_order=3) == 3
    with pytest.raises(ValueError, match="min_order"):
        select_order(s, min_order=5, max_order=4)
    noise_free = np.concatenate([[6.6, 0.45, 0.34, 0.32], np.full(56, 1e-15)])
    assert select_order(noise_free) == 4


@pytest.mark.parametrize(
    "values, message",
    [([1.0], "at least 2"), ([1.0, 2.0], "non-increasing"), ([1.0, np.nan], "finite"), ([[1.0, 0.5]], "1-D")],
)
def test_select_order_rejects_bad_singular_values(values, message) -> None:
    with pytest.raises(ValueError, match=message):
        select_order(values)


def test_select_order_rejects_unknown_rule() -> None:
    with pytest.raises(ValueError, match="order rule"):
        select_order([3.0, 2.0, 1.0], rule="aic")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def small() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    return rng.standard_normal((2000, 2)), rng.standard_normal((2000, 1))


@pytest.mark.parametrize(
    "case, message",
    [
        ("nan_u", r"u holds 1 non-finite values .*sample 10, channel 1"),
        ("inf_y", r"y holds 1 non-finite"),
        ("u_1d", r"u must be 2-D .*got 1-D .*reshape"),
        ("y_3d", r"y must be 2-D .*got 3-D"),
        ("no_channels", r"u must have at least one channel"),
        ("lengths", r"same number of samples; got u with 2000 and y with 1999"),
        ("complex", r"real numbers; got dtype complex128"),
        ("strings", r"real numbers"),
        ("zero_channel", r"u channel 1 is identically zero"),
    ],
)
def test_bad_data_raise_value_error(small, case, message) -> None:
    u, y = small[0].copy(), small[1].copy()
    if case == "nan_u":
        u[10, 1] = np.nan
    elif case == "inf_y":
        y[5, 0] = np.inf
    elif case == "u_1d":
        u = u[:, 0]
    elif case == "y_3d":
        y = y[:, :, None]
    elif case == "no_channels":
        u = u[:, :0]
    elif case == "lengths":
        y = y[:-1]
    elif case == "complex":
        u = u.astype(complex)
    elif case == "strings":
        u = u.astype(str)
    elif case == "zero_channel":
        u[:, 1] = 0.0
    with pytest.raises(ValueError, match=message):
        n4sid(u, y)


def test_too_short_recording_says_how_many_samples_are_needed() -> None:
    need = minimum_samples(2, 1, 20)
    assert need == 2 * 20 * 4 - 1
    rng = np.random.default_rng(2)
    u, y = rng.standard_normal((need - 1, 2)), rng.standard_normal((need - 1, 1))
    with pytest.raises(ValueError, match=rf"too short.*at least {need} samples.*got {need - 1}"):
        n4sid(u, y)
    n4sid(np.vstack([u, u[:1]]), np.vstack([y, y[:1]]), order=1)  # exactly enough is accepted


@pytest.mark.parametrize(
    "shapes, message",
    [(((2, 5000), (1, 5000)), "same number of samples.*transposed"), (((3, 5000), (3, 5000)), "too short.*transposed")],
)
def test_transposed_arrays_get_a_hint(shapes, message) -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match=message):
        n4sid(rng.standard_normal(shapes[0]), rng.standard_normal(shapes[1]))


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"order": 0}, ValueError, r"order must be between 1 and \(block_rows-1\)\*l = 19"),
        ({"order": 20}, ValueError, r"order must be between 1 and .* got 20"),
        ({"order": 5, "block_rows": 5}, ValueError, r"= 4 for block_rows=5"),
        ({"block_rows": 1}, ValueError, r"block_rows must be >= 2; got 1"),
        ({"max_order": 50}, ValueError, r"max_order must be between 1 and 19; got 50"),
        ({"order_rule": "aic"}, ValueError, r"order_rule must be"),
        ({"method": "svd"}, ValueError, r"method must be 'auto', 'gram', 'ridge' or 'qr'"),
        ({"weighting": "n4sid"}, ValueError, r"weighting must be 'auto', 'cva', 'moesp' or 'predictor'"),
        ({"order": 2.0}, TypeError, r"order must be an integer; got float"),
        ({"order": True}, TypeError, r"order must be an integer; got a bool"),
        ({"block_rows": "20"}, TypeError, r"block_rows must be an integer; got str"),
        ({"blockrows": 20}, TypeError, r"unexpected keyword argument"),
    ],
)
def test_bad_options_raise(small, kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        n4sid(small[0], small[1], **kwargs)


def test_numpy_integer_options_are_accepted(small) -> None:
    result = n4sid(small[0], small[1], order=np.int64(2), block_rows=np.int32(10))
    assert (result.order, result.block_rows) == (2, 10)


def test_ridge_route_on_lowpassed_inputs_matches_householder() -> None:
    """Inputs low-passed at 2 Hz at 500 Hz (the paper's EEG features) make the Hankel Gram matrix
    numerically singular; the ridged Gram route must then give the Householder route's model."""
    from scipy import signal

    rng = np.random.default_rng(21)
    sos = signal.butter(2, 2.0, fs=500.0, output="sos")
    n, m, l = 20_000, 3, 3
    u = signal.sosfilt(sos, rng.standard_normal((n, m)), axis=0)
    a = np.diag([0.998, 0.995, 0.99])
    b = rng.standard_normal((3, m)) * 0.01
    c = rng.standard_normal((l, 3))
    x = np.zeros(3)
    y = np.empty((n, l))
    for k in range(n):
        y[k] = c @ x
        x = a @ x + b @ u[k]
    y_clean = y.copy()
    y += 0.05 * y.std(axis=0) * signal.sosfilt(sos, rng.standard_normal((n, l)), axis=0) * 10
    auto = n4sid(u, y, order=3)
    qr = n4sid(u, y, order=3, method="qr")
    assert auto.method == "ridge" and qr.method == "qr"
    with pytest.raises(ValueError, match="ill-conditioned"):
        n4sid(u, y, order=3, method="gram")

    def simulate(res):
        xs, out = np.zeros(res.order), np.empty((n, l))
        for k in range(n):
            out[k] = res.C @ xs + res.D @ u[k]
            xs = res.A @ xs + res.B @ u[k]
        return out

    ya, yq = simulate(auto), simulate(qr)
    vaf = 1 - np.var(ya - yq, axis=0) / np.var(yq, axis=0)
    assert np.all(vaf > 0.999), vaf
    assert np.all(1 - np.var(ya - y_clean, axis=0) / np.var(y_clean, axis=0) > 0.95)


def test_simulation_input_matrices_recover_b_and_d() -> None:
    from shared.sysid import simulation_input_matrices

    rng = np.random.default_rng(8)
    a = np.diag([0.95, 0.8, 0.5])
    b = rng.standard_normal((3, 2))
    c = rng.standard_normal((2, 3))
    d = rng.standard_normal((2, 2))
    recs_u, recs_y = [], []
    for n in (700, 500):
        u = rng.standard_normal((n, 2))
        x = np.zeros(3)
        y = np.empty((n, 2))
        for k in range(n):
            y[k] = c @ x + d @ u[k]
            x = a @ x + b @ u[k]
        recs_u.append(u)
        recs_y.append(y)
    b_hat, d_hat = simulation_input_matrices(a, c, recs_u, recs_y)
    np.testing.assert_allclose(b_hat, b, atol=1e-8)
    np.testing.assert_allclose(d_hat, d, atol=1e-8)
    b0, d0 = simulation_input_matrices(a, c, recs_u, recs_y, feedthrough=False)
    assert np.all(d0 == 0) and not np.allclose(b0, b, atol=1e-3)
    with pytest.raises(ValueError, match="as many output as input"):
        simulation_input_matrices(a, c, recs_u, recs_y[:1])
