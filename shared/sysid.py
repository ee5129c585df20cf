"""N4SID subspace identification of the decoding model, Section II-C of the paper (eqs. 9-24).

The model is the combined deterministic-stochastic state-space system

.. math::

    x_{k+1} = A x_k + B u_k + w_k, \\qquad y_k = C x_k + D u_k + v_k, \\qquad
    \\operatorname{cov}\\begin{bmatrix} w \\\\ v \\end{bmatrix}
    = \\begin{bmatrix} Q & S \\\\ S^T & R \\end{bmatrix}

(eq. 9 with the feed-through ``D`` of eq. 11, noise covariances of eq. 24).  :func:`n4sid` follows the
robust combined algorithm of Van Overschee & De Moor (Automatica 30(1), 1994, and their 1996 book,
Fig. 4.8), which the paper cites as [17], [18], with ``A, C`` from the shift invariance of ``Gamma_i``
in step 5 when the outputs are numerically deterministic (as the paper's low-passed positions are),
and from a predictor-based route (step 5b: a VARX predictor takes the future inputs out, canonical
variates give the states) when they are noisy (issue 16: more accurate poles, same cost).  Each step
and the paper's equation it carries out:

1. **Block Hankel matrices (eq. 12).**  Inputs and outputs are scaled to unit RMS per channel (the
   subspace weighting, the order rule and the conditioning then do not depend on units; the matrices are
   scaled back at the end).  The past/future Hankel matrices ``U_{0|i-1}, U_{i|2i-1}, Y_{0|i-1},
   Y_{i|2i-1}`` with ``i = block_rows`` and ``j = N - 2i + 1`` columns are stacked in the order
   ``H = [U_f; U_p; Y_p; Y_f] / sqrt(j)``.
2. **LQ factorisation** ``H = L Q^T`` (``L`` lower triangular, ``Q`` with orthonormal columns, never
   formed).  Every projection of eqs. 13, 17-20 is a product of a block of ``L`` with ``Q^T``, so all
   later steps work on ``L`` (``2i(m+l)`` square) and cost nothing in ``N``.  ``L`` is computed without
   forming ``H``: its Gram matrix ``H H^T`` is assembled from ``2i`` lagged correlations of the data
   plus boundary corrections (the block-Hankel structure), and ``L^T`` is its Cholesky factor.  When the
   Cholesky fails or ``cond(L)`` exceeds ``1e7`` (backward error of the Gram route ``eps*cond(L)`` would
   pass ~1e-9), the Cholesky is retried on ``H H^T + delta I`` with ``delta = 1e-12`` times the mean
   diagonal (on unit-RMS channels): the exact LQ of ``H`` augmented by a tiny ridge, i.e. projections
   computed as ridge regressions that only damp directions holding less than 1e-12 of the energy.
   Such directions are not information: 40 lagged copies of a signal low-passed at 2 Hz and sampled
   at 500 Hz (the paper's EEG features) are collinear to below double precision, so even the
   Householder route computes them from rounding.  On such data the ridge model's decoded positions
   agree with the Householder model's to ~1e-4 in CC, at a quarter of the time (tests check it).  If
   that too fails the conditioning test, a blocked Householder QR of ``H^T`` (chunks of columns of
   ``H``, memory independent of ``N``) is used.  ``method="gram"`` / ``"ridge"`` / ``"qr"`` force one
   route.
3. **Projections (eq. 13).**  ``Z_i = Y_f / [U_p; U_f; Y_p]`` and
   ``Z_{i+1} = Y_{i+1|2i-1} / [U_p; U_f; Y_{0|i}]`` are leading blocks of ``L``.  The oblique projection
   of eq. 14, ``T = Y_f /_{U_f} [U_p; Y_p]``, is weighted on the right by the projector orthogonal to
   ``U_f`` (``W2``, the robust algorithm's choice: the column space, i.e. ``Gamma_i``, is unchanged and
   the weighted matrix is simply the block ``L_32`` of ``L``, no inverse needed).  The unweighted ``T``
   of eq. 14 needs ``L_22^+`` and was tried: with inputs low-passed at 2 Hz at 500 Hz, as the paper's
   EEG features are, its poles were off by 0.3-1.7, the weighted ones within 0.01.  On noisy,
   well-conditioned data (the random systems of ``benchmarks/bench_sysid_accuracy.py``) it was no
   better either: per-system RMS pole error over 4 draws of seeds 0..19, median / worst, 0.0048 /
   0.040 unweighted against 0.0040 / 0.048 weighted (``W1 = I``), with CVA's ``W1`` 0.0045 / 0.033
   against 0.0041 / 0.032; over 3 draws of seeds 20..59, 0.0041 / 0.014 against 0.0043 / 0.011.
4. **SVD and order (eqs. 15-16).**  ``L_32 = U S V^T``; ``singular_values`` are ``S``, and the order is
   chosen from them by :func:`select_order` (rule documented there) unless ``order=`` is given.
   ``Gamma_i`` is then taken from the SVD of ``W1 L_32`` with the canonical-variate (CVA) weight on
   the left, ``W1 = (Y_f Pi_{Uf-perp} Y_f^T)^{-1/2}`` (``Y_f Pi_{Uf-perp}`` is ``[L_32 L_33]`` on
   ``[Q_2; Q_3]^T``): ``W1 L_32 = U_w S_w V_w^T``, ``Gamma_i = W1^{-1} U_{w,1} S_{w,1}^{1/2}``.  ``W1``
   whitens the part of the future outputs that the future inputs do not explain, so the SVD ranks
   directions by how well the past predicts them (canonical correlations), not by their energy.
   With ``W1 = I`` (``weighting="moesp"``, the model before issue 16) a mode the outputs show weakly
   next to a dominant one competes with the noise's energy: on a system with a dominant pole at
   0.968 and a weak pair of radius 0.85 the pair came out 0.02-0.49 off over 6 noise draws, with CVA
   0.004-0.033 (the test of this system, seed 261 of ``benchmarks/bench_sysid_accuracy.py``).  Over
   that benchmark's 20 random systems (n = 4, m = 6, l = 3, N = 30,000, coloured inputs, 10 dB) the
   median / worst pole error went from 0.0045 / 0.047 to 0.0042 / 0.034; over 40 other such systems
   with 5 noise draws each, the per-system RMS error was lower on 23 of them, by 2.5 % in geometric
   mean: on typical systems the weighting matters little.  What remains on the hardest systems is
   largely the data's: a prediction-error (maximum-likelihood) fit, some 200 times slower, is off by
   0.013 where CVA is off by 0.031 (RMS over 5 draws of that benchmark's seed 12); started from the
   true system it is off by 0.0134, 0.0076 and 0.0124 on three draws of seed 12 (the first the
   benchmark's) and by 0.0062, 0.0074 and 0.0115 on seed 18.
   CVA presumes that the outputs carry noise in every direction, i.e. that ``Y_f Pi_{Uf-perp} Y_f^T``
   is well conditioned: its smallest eigenvalue is 3e-4 of its largest on the tests' 10 dB system,
   3e-9 at 60 dB.  Positions low-passed at 3 Hz and sampled at the EEG rate are not: on every fit of
   ``benchmarks/synthetic_quality.py`` (EEG and EMG, every experiment) the ratio was 1.2e-13 or less,
   i.e. rounding.  The canonical correlations are then all near 1, CVA's ranking is decided by
   rounding and favours the slowest, most predictable directions; forced on that data, the paper's
   literal B and D (``fit --focus prediction``) decoded Experiment II 58/66/323 cm RMS off instead
   of 7.5/5.4/9.3 cm (3 trials; the default decoder, whose B and D are re-fitted, moved by -0.01 to
   +0.04 of mean CC).  So ``weighting="auto"`` (the default) uses the predictor route of step 5b,
   which contains the same canonical-variate step and needs the same noise, while that ratio is at
   least ``CVA_MIN_EIGENVALUE_RATIO`` (1e-8), and ``W1 = I`` below it, which keeps the paper's
   pipeline on the model it had; ``"cva"``, ``"moesp"`` and ``"predictor"`` force one.  With CVA forced
   on rank-deficient data, ``W1``'s eigenvalues are floored at ``CVA_FLOOR`` (1e-12) of the largest so
   that the weight stays finite; the directions this amplifies carry rounding only.  The singular
   values are those of ``W1 = I`` under every route because the order rule was tuned on them.
5. **A and C from the shift invariance of** ``Gamma_i`` **(eq. 10).**  ``Gamma_{i-1} A`` is ``Gamma_i``
   without its first block row, solved by least squares; ``C`` is the first block row.  With
   ``W1 = I`` this *is* eq. 23's ``A = H_11, C = H_21`` over the state sequences ``Gamma_i^+ Z_i``,
   ``Gamma_{i-1}^+ Z_{i+1}`` and ``U_f``: ``U_f`` absorbs the first block of columns of ``Q^T``, the
   states' other columns are ``S_1^{1/2} V_1^T`` and ``L_32 V_1 = U_1 S_1``, so both give
   ``Gamma_{i-1}^+ Gamma_i^{(shifted)}`` (equal to ~1e-9 in the tests).  With the CVA ``Gamma_i`` the two
   differ, and the shift was the more accurate: over 40 fits (20 random systems, 2 noise draws) the RMS
   of the worst pole error was 0.0045 against 0.0053 from eq. 23.  Eigenvalues of ``A`` outside the
   unit circle (possible on short or badly excited data) are reflected, ``lambda -> 1/conj(lambda)``,
   inside a real Schur form, so the model is always usable for decoding (``stabilize=False`` keeps
   them; ``reflected_poles`` counts them; this applies to step 5b's ``A`` too).

   **5b. The predictor-based route** (``weighting="predictor"``, the default on noisy outputs;
   :func:`_predictor_a_c`).  Steps 3-5 remove the future inputs by projecting onto their orthogonal
   complement.  With coloured inputs that also removes the part of the state the past inputs share
   with the future ones, i.e. much of the signal (AR(1) inputs with pole 0.9 in the benchmark).  The
   predictor route removes instead the future inputs' *effect*, which the innovation predictor
   ``x+ = Abar x + Bbar u + K y`` (``Abar = A - KC``) makes linear: a VARX of order ``p``,
   ``y_t = D u_t + sum_k Xi_k z_{t-k} + e_t``, estimates its Markov parameters ``Xi_k = C Abar^{k-1}
   [Bbar K]``; the corrected future ``y_{t+s} - D u_{t+s} - sum_{k<=s} Xi_k z_{t+s-k}`` is
   ``C Abar^s x_t + e_{t+s}``; the canonical variates of ``Gamma K_p`` (built from ``Xi``, whitened by
   the corrected future's covariance on the left and the past's on the right) give the states
   ``x_t`` as a map of the past; ``[C, D]`` and then ``A`` (with ``B, K``) are regressions of ``y_t``
   on ``[x_t, u_t]`` and of ``x_{t+1}`` on ``[x_t, u_t, e_t]`` (the SSARX / PBSID family of Jansson
   and Chiuso).  Every sequence is a row combination of the block Hankel matrix, so all of it is
   linear algebra on its Gram matrix ``L L^T`` (no pass over the data; about 1 ms).  Of the ``2i``
   block rows, ``p = i + i/4`` are past (25 at ``i = 20``; against ``p = i`` it lowered the worst
   per-system RMS error below from 0.018 to 0.014 on seeds 20..59 and from 0.024 to 0.020 on seeds
   0..19, 4 draws, at the same median; ``p = 3i/4`` was worse, ``p = 3i/2`` no better), ``f = 2i - p``
   future (``p = i`` when ``f l`` would not exceed ``n``).  Over fits of the
   accuracy benchmark's systems (worst pole error of each fit; median / 90th percentile / worst over
   fits, then the median and worst per-system RMS): seeds 0..19, 3 draws each, predictor 0.0034 /
   0.011 / 0.030 and 0.0036 / 0.021, CVA 0.0039 / 0.012 / 0.035 and 0.0042 / 0.027, the benchmark's
   textbook N4SID 0.0039 / 0.011 / 0.063 and 0.0043 / 0.045; seeds 20..59, 2 draws, predictor
   0.0029 / 0.0064 / 0.020 and 0.0032 / 0.017, CVA 0.0037 / 0.0074 / 0.013 and 0.0037 / 0.0099,
   textbook 0.0039 / 0.0087 / 0.015 and 0.0040 / 0.014.  So the typical error drops by 15-20 %
   against either; the worst systems stay near the maximum-likelihood fit's floor (step 4), and on
   some (seed 26) CVA is the better of the two.  Choosing between the two models by their
   prediction-error likelihood (about 40 ms more) did not help: 0.0029 / 0.0064 / 0.020 on seeds
   20..59, unchanged.  The VARX leaves out ``Abar^p x_{t-p}``, so the route needs a fast predictor.
   With white measurement noise only (no process noise) the Kalman gain is small and ``Abar`` nearly
   as slow as ``A``: on the benchmark's 20 systems with that noise (``--measurement-noise-only``) the
   predictor route's median / worst were 0.0040 / 0.038 against CVA's 0.0029 / 0.029 (seeds 20..59:
   0.0043 / 0.018 against 0.0036 / 0.015).  So ``weighting="auto"`` computes the predictor's
   ``rho(Abar)^p`` (``K`` from the last regression) and takes CVA when it is at least
   ``PREDICTOR_MAX_TRUNCATION`` (0.02): with measurement noise only it was 0.025-0.24 on seeds 0..19
   and CVA was chosen on all 60 systems; with the default noise it was below 0.02 on 53 of 60 and
   the rule gave 0.0034 / 0.011 (seeds 0..19) and 0.0029 / 0.014 (seeds 20..59), as the predictor
   route alone.  On the benchmark (same run): ours 0.0035 / 0.011, CVA 0.0042 / 0.034, the textbook
   N4SID 0.0034 / 0.023, SIPPY 0.0045 / 0.057, at 88 times SIPPY's speed; with measurement noise
   only, ours (= CVA) 0.0029 / 0.029, textbook 0.0039 / 0.056, SIPPY 0.0036 / 0.15, where the
   maximum-likelihood fit of the worst system (seed 18) is itself 0.019 off.
6. **B and D (eqs. 21-22).**  ``Gamma_i`` and ``Gamma_{i-1}`` are rebuilt from ``A, C`` (eq. 10).  The
   input terms ``H_12, H_22`` of eq. 20 are linear in ``[D; B]`` through the Toeplitz matrices ``H_i,
   H_{i-1}`` (eq. 11).  Rather than fitting ``H_12, H_22`` freely and solving eqs. 21-22 afterwards, the
   residual of eq. 20 is minimised over ``B, D`` directly (one linear least-squares problem with
   ``(n+l)m`` unknowns), the equivalent robust formulation.
7. **Noise covariances (eq. 24).**  ``[Q S; S^T R]`` is the covariance of the residuals ``rho_1,
   rho_2`` of that fit, symmetric positive semi-definite by construction.  Because the states of eq. 20
   are Kalman-filter estimates, these describe the innovation form of the system: ``R`` is the
   one-step prediction-error covariance ``Re``, ``Q ~ K Re K^T`` and ``S ~ K Re`` with ``K`` the Kalman
   gain (``Q`` may be near-singular when ``n > l``).  A Kalman filter built from ``(A, C, Q, R, S)``
   therefore reproduces the optimal one-step predictor.

The data are not centred here: the paper's preprocessing removes the means (eqs. 2-3) before
identification.  The function is deterministic (no random numbers) and its memory is linear in ``N``
(the scaled data, one ``(N, m+l)`` array, plus, on the QR route, one chunk of ``H``).
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

__all__ = ["N4SIDResult", "n4sid", "select_order", "minimum_samples", "reflect_unstable_poles", "simulation_input_matrices"]

FloatArray = NDArray[np.float64]

#: The Gram (Cholesky) route is trusted while cond(L) stays below this; see step 2 of the module notes.
GRAM_COND_LIMIT = 1e7
#: ``weighting="auto"`` uses the predictor route (step 5b) while the smallest eigenvalue of ``Y_f Pi_{Uf-perp} Y_f^T``
#: is at least this share of its largest, i.e. while the outputs carry noise in every direction (step 4 of the notes).
CVA_MIN_EIGENVALUE_RATIO = 1e-8
#: ``weighting="auto"`` keeps the predictor route while ``|eig(A - K C)|^p``, the share of the state that its VARX of
#: order ``p`` leaves out, stays below this, and uses CVA above (step 5b of the notes).
PREDICTOR_MAX_TRUNCATION = 0.02
#: Eigenvalue floor of the CVA weight's covariance, relative to its largest eigenvalue (step 4 of the notes).
CVA_FLOOR = 1e-12
#: Rows of H^T per chunk on the Householder route (about 32 MB at 2i(m+l) = 360).
_QR_CHUNK_BYTES = 32 * 2**20


@dataclass(frozen=True, eq=False)
class N4SIDResult:
    """An identified model ``x+ = A x + B u + w, y = C x + D u + v``, ``cov[w; v] = [[Q, S], [S^T, R]]``.

    Attributes
    ----------
    A, B, C, D : ndarray
        State-space matrices, shapes ``(n, n), (n, m), (l, n), (l, m)`` (eq. 9, 11).
    Q, R, S : ndarray
        Process, measurement and cross noise covariances, ``(n, n), (l, l), (n, l)`` (eq. 24).
    singular_values : ndarray
        Singular values of the weighted projection (eq. 15), the evidence for the order, on data scaled to
        unit RMS per channel.
    order : int
        The state dimension ``n``.
    block_rows : int
        ``i``, the number of block rows of the past and future Hankel matrices (eq. 12).
    method : str
        ``"gram"``, ``"ridge"`` or ``"qr"``: how the LQ factor was computed.
    reflected_poles : int
        How many eigenvalues of the least-squares ``A`` lay outside the unit circle and were reflected.
    weighting : str
        ``"predictor"``, ``"cva"`` or ``"moesp"``: the route that gave ``A, C`` (steps 4-5b of the module
        notes): the predictor-based route, or ``Gamma_i`` with the left weight ``W1`` of CVA or ``W1 = I``.
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    Q: FloatArray
    R: FloatArray
    S: FloatArray
    singular_values: FloatArray
    order: int
    block_rows: int
    method: str
    reflected_poles: int
    weighting: str

    @property
    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of ``A``."""
        return np.linalg.eigvals(self.A)


def minimum_samples(n_inputs: int, n_outputs: int, block_rows: int) -> int:
    """Fewest samples :func:`n4sid` accepts: the Hankel matrix needs at least as many columns as rows.

    ``j = N - 2i + 1 >= 2i(m + l)``, i.e. ``N >= 2i(m + l + 1) - 1``.
    """
    return 2 * block_rows * (n_inputs + n_outputs + 1) - 1


#: Share of the span ``log s_1 - log(median s)`` added to the distance to the floor in the "floor_gap" rule.
FLOOR_GAP_SOFTENING = 0.05


def select_order(
    singular_values: ArrayLike,
    rule: Literal["floor_gap", "midpoint", "gap"] = "floor_gap",
    max_order: int | None = None,
    min_order: int = 1,
) -> int:
    """Choose the model order from the singular values of eq. 15.

    A system of order ``n`` leaves ``n`` singular values above a noise floor that shrinks like
    ``1/sqrt(N)``; the floor is not flat, and the system's own values can span orders of magnitude (a
    slow pole dominates ``s_1``).  All rules work on ``x_k = log s_k``, with values below ``s_1 * eps``
    raised to it so that exact zeros (noise-free data) stay finite.

    Rules
    -----
    ``"floor_gap"`` (default)
        The noise floor is the median ``x_med`` (the order is assumed below half the number of singular
        values).  Among ``n < len(s) / 2`` choose the largest score
        ``(x_n - x_{n+1}) / (x_{n+1} - x_med + c (x_1 - x_med))``, ``c = 0.05``: the drop after ``s_n``
        measured against how far ``s_{n+1}`` still lies above the floor.  The order edge is a large drop
        that lands on the floor; a large drop inside the system's group (``s_1 / s_2``) lands far above
        it, and drops inside the floor are small.  The softening ``c`` keeps the score finite at the
        floor.  On simulated systems (n = 4, 3,000-30,000 samples, 0-20 dB, white or coloured inputs,
        block rows 10-30) it found the order more often than the two rules below.
    ``"midpoint"``
        The number of singular values with ``x_n > (x_1 + x_last) / 2`` (also known as the MOE rule).
    ``"gap"``
        The ``n`` with the largest drop ``x_n - x_{n+1}`` (the classic rule, e.g. SLICOT ``IB01OD`` with
        a negative tolerance); it fails when ``s_1 / s_2`` is the largest ratio.

    Parameters
    ----------
    singular_values : array_like
        Non-increasing, non-negative singular values (as in :attr:`N4SIDResult.singular_values`).
    rule : {"floor_gap", "midpoint", "gap"}
        The rule above.
    max_order : int, optional
        Upper bound of the search.  Defaults to ``len(singular_values) - 1``.
    min_order : int
        Lower bound of the search (1 by default).  With bounds, every rule chooses among the orders
        between them (a prior such as the paper's n in {2, ..., 4} restricts the search rather than
        clipping an unrestricted choice).

    Returns
    -------
    int
        The selected order, between ``min_order`` and ``max_order``.
    """
    s = np.asarray(singular_values, dtype=np.float64)
    if s.ndim != 1 or s.size < 2:
        raise ValueError(f"need a 1-D array of at least 2 singular values; got shape {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s < 0.0) or np.any(np.diff(s) > 0.0):
        raise ValueError("singular values must be finite, non-negative and non-increasing")
    top = s.size - 1 if max_order is None else _check_int(max_order, "max_order")
    if not 1 <= top <= s.size - 1:
        raise ValueError(f"max_order must be between 1 and {s.size - 1}; got {top}")
    low = _check_int(min_order, "min_order")
    if not 1 <= low <= top:
        raise ValueError(f"min_order must be between 1 and max_order={top}; got {low}")
    if rule not in ("floor_gap", "midpoint", "gap"):
        raise ValueError(f"order rule must be 'floor_gap', 'midpoint' or 'gap'; got {rule!r}")
    if s[0] == 0.0:
        return low
    x = np.log(np.maximum(s, s[0] * np.finfo(np.float64).eps))
    if rule == "midpoint":
        n = int(np.count_nonzero(x > 0.5 * (x[0] + x[-1])))
    elif rule == "gap":
        cand = np.arange(low, top + 1)
        n = int(cand[np.argmax(x[cand - 1] - x[cand])])
    else:
        floor = float(np.median(x))
        span = x[0] - floor
        if span <= 0.0:  # (nearly) all equal: no evidence for any state beyond the first
            return low
        cand = np.arange(1, max(2, s.size // 2))
        cand = cand[(cand >= low) & (cand <= top)]
        if cand.size == 0:
            cand = np.arange(low, top + 1)
        score = (x[cand - 1] - x[cand]) / (x[cand] - floor + FLOOR_GAP_SOFTENING * span)
        n = int(cand[np.argmax(score)])
    return min(max(n, low), top)


# --------------------------------------------------------------------------- input checks


def _as_signal(x: ArrayLike, name: str) -> FloatArray:
    try:
        a = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} must be a 2-D numeric array; could not convert it: {exc}") from None
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name} must hold real numbers; got dtype {a.dtype}")
    if a.ndim != 2:
        raise ValueError(
            f"{name} must be 2-D with shape (N, channels); got {a.ndim}-D shape {a.shape}"
            + (" (use .reshape(-1, 1) for one channel)" if a.ndim == 1 else "")
        )
    if a.shape[1] < 1:
        raise ValueError(f"{name} must have at least one channel; got shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        k, c = np.argwhere(bad)[0]
        raise ValueError(
            f"{name} holds {int(bad.sum())} non-finite values (NaN or inf); first at sample {k}, channel {c}"
        )
    return a


def _check_int(value: object, name: str) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer; got a bool ({value})")
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be an integer; got {type(value).__name__} {value!r}") from None


# --------------------------------------------------------------------------- LQ factor


def _hankel_order(m: int, l: int, i: int) -> NDArray[np.intp]:
    """Row permutation from the interleaved Hankel (block row r, channel c -> r*(m+l)+c) to [Uf;Up;Yp;Yf]."""
    p = m + l
    past, future = np.arange(i), np.arange(i, 2 * i)

    def rows(blocks: NDArray[np.intp], chans: NDArray[np.intp]) -> NDArray[np.intp]:
        return (blocks[:, None] * p + chans[None, :]).ravel()

    u_ch, y_ch = np.arange(m), np.arange(m, p)
    return np.concatenate([rows(future, u_ch), rows(past, u_ch), rows(past, y_ch), rows(future, y_ch)])


def _gram(z: FloatArray, two_i: int) -> FloatArray:
    """``H H^T`` of the interleaved block Hankel matrix of ``z`` (N, p) with ``two_i`` block rows.

    Block ``(r, r+d)`` is ``sum_{t=r}^{r+j-1} z_t z_{t+d}^T``: the lag-``d`` correlation over the first
    ``j`` samples, corrected by the ``r`` samples that enter at the end and leave at the start.
    """
    n_samples, p = z.shape
    j = n_samples - two_i + 1
    gram = np.empty((two_i, p, two_i, p))
    head = z[:j].T
    for d in range(two_i):
        base = head @ z[d : d + j]
        k = two_i - 1 - d  # number of corrections (block rows below the first on this diagonal)
        enter = np.einsum("qa,qb->qab", z[j : j + k], z[j + d : j + d + k])
        leave = np.einsum("qa,qb->qab", z[:k], z[d : d + k])
        blocks = np.empty((k + 1, p, p))
        blocks[0] = base
        np.cumsum(enter - leave, axis=0, out=blocks[1:])
        blocks[1:] += base
        r = np.arange(k + 1)
        gram[r, :, r + d, :] = blocks
        if d:
            gram[r + d, :, r, :] = blocks.transpose(0, 2, 1)
    return gram.reshape(two_i * p, two_i * p)


#: Relative ridge of the second Gram attempt (step 2 of the module notes).
GRAM_RIDGE = 1e-12


def _r_from_gram(z: FloatArray, two_i: int, perm: NDArray[np.intp], gram: FloatArray | None = None,
                 ridge: float = 0.0) -> FloatArray | None:
    """Upper-triangular ``R = L^T`` from the Cholesky of the Gram matrix, or None if untrustworthy."""
    j = z.shape[0] - two_i + 1
    if gram is None:
        gram = _gram(z, two_i)[np.ix_(perm, perm)] / j
    if ridge:
        gram = gram + np.diag(np.full(gram.shape[0], ridge * float(np.trace(gram)) / gram.shape[0]))
    try:
        r = sla.cholesky(gram, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    rcond, info = sla.lapack.dtrcon(r, norm="1", uplo="U", diag="N")
    if info != 0 or not rcond > 1.0 / GRAM_COND_LIMIT:
        return None
    return r


def _r_from_qr(z: FloatArray, two_i: int, perm: NDArray[np.intp]) -> FloatArray:
    """Upper-triangular ``R = L^T`` by Householder QR of ``H^T``, a chunk of columns of ``H`` at a time.

    Each step factors ``[R; H_chunk^T]`` (LAPACK ``dgeqrt``), so memory is one chunk, not ``N``.
    """
    n_samples, p = z.shape
    j = n_samples - two_i + 1
    rows = two_i * p
    # Row r*p + c of the interleaved H is z[r : r + j, c]; perm puts it in the [Uf; Up; Yp; Yf] order.
    block, channel = np.divmod(perm, p)
    chunk = max(rows, _QR_CHUNK_BYTES // (8 * rows))
    buf = np.zeros((rows + chunk, rows), order="F")
    top = buf.T  # C-ordered view: its row k is column k of buf, i.e. row k of the H chunk
    have = 0  # leading rows of buf holding the running R (none before the first chunk)
    for start in range(0, j, chunk):
        count = min(chunk, j - start)
        for k in range(rows):  # copy the chunk straight into place: no temporary of its size
            r0 = start + block[k]
            top[k, have : have + count] = z[r0 : r0 + count, channel[k]]
        used = have + count
        # A full buffer is passed as is (overwritten in place); a shorter slice is copied by f2py.
        a, _, info = sla.lapack.dgeqrt(32, buf if used == buf.shape[0] else buf[:used], overwrite_a=True)
        if info != 0:
            raise np.linalg.LinAlgError(f"dgeqrt failed with info={info}")
        buf[:rows] = np.triu(a[:rows])  # j >= rows, so every step leaves a full R
        have = rows
    r = np.array(buf[:rows])
    r /= np.sqrt(j)
    # Householder leaves signs free; make the diagonal non-negative, as Cholesky's is.
    sign = np.where(np.diag(r) < 0.0, -1.0, 1.0)
    return r * sign[:, None]


# --------------------------------------------------------------------------- helpers


def reflect_unstable_poles(a: ArrayLike) -> tuple[FloatArray, int]:
    """Reflect the eigenvalues of ``a`` that lie outside the unit circle, ``lambda -> 1/conj(lambda)``.

    Works in the real Schur form ``a = Z T Z^T``: a real eigenvalue ``t > 1`` in magnitude becomes
    ``1/t``; a 2x2 block of a complex pair of radius ``r > 1`` is divided by ``r^2``.  Only the diagonal
    blocks change, so the other eigenvalues and the invariant subspaces are kept; the reflected mode
    keeps its frequency and time constant ``|log r|`` (step 5 of the module notes).

    Parameters
    ----------
    a : array_like, shape (n, n)
        A real square matrix.

    Returns
    -------
    a_stable : ndarray, shape (n, n)
        ``a`` itself (as float64) when no eigenvalue lies outside the unit circle.
    count : int
        How many eigenvalues were reflected.
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"a must be a square matrix; got shape {a.shape}")
    if a.size == 0 or np.max(np.abs(np.linalg.eigvals(a))) <= 1.0:
        return a, 0
    t, z = sla.schur(a, output="real")
    n, k, count = a.shape[0], 0, 0
    while k < n:
        if k + 1 < n and t[k + 1, k] != 0.0:  # 2x2 block: a complex pair of radius sqrt(det)
            blk = t[k : k + 2, k : k + 2]
            radius2 = blk[0, 0] * blk[1, 1] - blk[0, 1] * blk[1, 0]
            if radius2 > 1.0:
                t[k : k + 2, k : k + 2] = blk / radius2  # lambda / |lambda|^2 = 1 / conj(lambda)
                count += 2
            k += 2
        else:
            if abs(t[k, k]) > 1.0:
                t[k, k] = 1.0 / t[k, k]
                count += 1
            k += 1
    return z @ t @ z.T, count


def _sqrt_and_inverse_sqrt(ev: FloatArray, vec: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``M^{1/2}`` and ``M^{-1/2}`` of ``M = vec diag(ev) vec^T``, eigenvalues floored at ``CVA_FLOOR`` of the largest.

    The floor keeps ``W1`` finite when the future outputs' residual is rank deficient (noise-free data,
    ``weighting="cva"`` forced): the directions it amplifies carry only rounding, and ``W1^{-1}`` maps
    them back to it.
    """
    ev = np.maximum(ev, CVA_FLOOR * ev[-1])
    root = np.sqrt(ev)
    return (vec * root) @ vec.T, (vec / root) @ vec.T


def _predictor_a_c(gram: FloatArray, where: NDArray[np.intp], m: int, l: int, i: int,
                   n: int) -> tuple[FloatArray, FloatArray, float]:
    """``A, C`` by the predictor-based route (step 5b of the module notes), and ``rho(Abar)^p``.

    ``gram`` is ``H H^T / j`` of the block Hankel matrix with ``2i`` block rows (block row ``r`` holds
    ``z_{t+r} = [u; y]_{t+r}``); row ``where[r*(m+l) + c]`` of it belongs to block row ``r``, channel ``c``.
    Every regression below is therefore an exact least-squares fit over the Hankel columns.  With ``t``
    at block row ``p`` (the past ``z_{t-p} .. z_{t-1}``) and ``f = 2i - p`` future block rows:

    1. the one-step predictor ``y_t = D u_t + sum_{k=1}^p Xi_k z_{t-k} + e_t`` (a VARX of order ``p``;
       ``Xi_k = C Abar^{k-1} [Bbar, K]`` are the Markov parameters of the innovation predictor
       ``x+ = Abar x + Bbar u + K y``);
    2. future outputs with the future inputs and outputs taken out through ``D, Xi``:
       ``Yt_{t+s} = y_{t+s} - D u_{t+s} - sum_{k=1}^{s} Xi_k z_{t+s-k} = C Abar^s x_t + e_{t+s}``;
    3. the states ``x_t``: canonical variates of ``Gamma K_p`` (block row ``s`` holds ``Xi_{s+1} ..
       Xi_p``, zero beyond), weighted by ``cov(Yt_f)^{-1/2}`` on the left and by the past's Cholesky
       factor on the right;
    4. ``[C, D]`` by regressing ``y_t`` on ``[x_t, u_t]``, then ``A`` by regressing ``x_{t+1}`` (the same
       map applied to the past one sample later) on ``[x_t, u_t, e_t]``.

    The third value returned is the spectral radius of ``Abar = A - K C`` (``K`` from the last
    regression) to the power ``p``: the relative size of the term ``Abar^p x_{t-p}`` step 1 leaves out.
    """
    p_ch = m + l
    past = i + i // 4 if (i - i // 4) * l > n else i
    fut = 2 * i - past
    width = gram.shape[0]

    def rows(first_block: int, blocks: int, first: int, count: int) -> NDArray[np.intp]:
        grid = np.arange(first_block, first_block + blocks)[:, None] * p_ch + np.arange(first, first + count)
        return where[grid.ravel()]

    def ridged(g: FloatArray) -> FloatArray:
        return g + np.eye(g.shape[0]) * (GRAM_RIDGE * float(np.trace(g)) / g.shape[0])

    def factor(g: FloatArray) -> tuple:
        try:
            return sla.cho_factor(g, check_finite=False)
        except np.linalg.LinAlgError:  # rank-deficient regressors (the route forced on deterministic data)
            return sla.cho_factor(ridged(g), check_finite=False)

    def solve(x: FloatArray, y: FloatArray) -> FloatArray:
        """Theta minimising |y - Theta x| over the Hankel columns (x, y: row maps onto H)."""
        gx = x @ gram
        return sla.cho_solve(factor(gx @ x.T), gx @ y.T, check_finite=False).T

    z_past = rows(0, past, 0, p_ch)
    u_now, y_now = rows(past, 1, 0, m), rows(past, 1, m, l)
    reg = np.concatenate([u_now, z_past])
    theta = sla.cho_solve(factor(gram[np.ix_(reg, reg)]), gram[np.ix_(reg, y_now)], check_finite=False).T
    d = theta[:, :m]
    xi = theta[:, m:].reshape(l, past, p_ch)  # coefficient of block row r, i.e. of lag past - r
    gk = np.zeros((fut * l, past * p_ch))
    y_tilde = np.zeros((fut * l, width))
    for s in range(fut):
        band = slice(s * l, (s + 1) * l)
        # Xi_{s+p-r} on block row r >= s: xi's block rows 0 .. p-1-s.
        gk[band, s * p_ch :] = xi[:, : past - s].reshape(l, -1)
        y_tilde[band, rows(past + s, 1, m, l)] = np.eye(l)
        y_tilde[band, rows(past + s, 1, 0, m)] -= d
        k = min(s, past)
        if k:  # Xi_1 .. Xi_k on block rows past+s-1 .. past+s-k: xi's block rows past-k .. past-1
            y_tilde[band, rows(past + s - k, k, 0, p_ch)] -= xi[:, past - k :].reshape(l, -1)
    ev, vec = np.linalg.eigh(y_tilde @ gram @ y_tilde.T)
    _, w_inv_sqrt = _sqrt_and_inverse_sqrt(ev, vec)
    chol = np.linalg.cholesky(ridged(gram[np.ix_(z_past, z_past)]))
    weighted = w_inv_sqrt @ gk @ chol
    s_w, u_w = np.linalg.eigh(weighted @ weighted.T)  # left singular vectors, ascending
    lead = u_w[:, ::-1][:, :n] / np.sqrt(np.sqrt(np.maximum(s_w[::-1][:n], np.finfo(np.float64).tiny)))
    to_state = lead.T @ w_inv_sqrt @ gk  # x_t = to_state z_past
    x_now = np.zeros((n, width))
    x_now[:, z_past] = to_state
    x_next = np.zeros((n, width))
    x_next[:, rows(1, past, 0, p_ch)] = to_state
    pick_u, pick_y = np.zeros((m, width)), np.zeros((l, width))
    pick_u[np.arange(m), u_now] = 1.0
    pick_y[np.arange(l), y_now] = 1.0
    cd = solve(np.vstack([x_now, pick_u]), pick_y)
    c = cd[:, :n]
    innovation = pick_y - c @ x_now - cd[:, n:] @ pick_u
    abk = solve(np.vstack([x_now, pick_u, innovation]), x_next)
    a = abk[:, :n]
    # The VARX of step 1 leaves out Abar^p x_{t-p}: its size is the predictor's spectral radius to the p.
    radius = float(np.abs(np.linalg.eigvals(a - abk[:, n + m :] @ c)).max())
    return a, c, radius**past

def _observability(a: FloatArray, c: FloatArray, i: int) -> FloatArray:
    """``Gamma_i = [C; CA; ...; CA^{i-1}]`` (eq. 10)."""
    blocks = [c]
    for _ in range(i - 1):
        blocks.append(blocks[-1] @ a)
    return np.vstack(blocks)


def _freeze(x: FloatArray) -> FloatArray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    x.setflags(write=False)
    return x


# --------------------------------------------------------------------------- the algorithm


def n4sid(
    u: ArrayLike,
    y: ArrayLike,
    order: int | None = None,
    block_rows: int = 20,
    *,
    order_rule: Literal["floor_gap", "midpoint", "gap"] = "floor_gap",
    max_order: int | None = None,
    min_order: int = 1,
    feedthrough: bool = True,
    stabilize: bool = True,
    method: Literal["auto", "gram", "ridge", "qr"] = "auto",
    weighting: Literal["auto", "cva", "moesp", "predictor"] = "auto",
) -> N4SIDResult:
    """Identify ``(A, B, C, D, Q, R, S)`` from inputs ``u`` and outputs ``y`` by N4SID (eqs. 10-24).

    The steps and the paper's equations they implement are listed in the module docstring.

    Parameters
    ----------
    u : array_like, shape (N, m)
        Inputs ``u_k`` (in the paper the PCA components of the EEG, eqs. 6-7).
    y : array_like, shape (N, l)
        Outputs ``y_k`` (the scaled positions, eq. 8), sampled on the same clock as ``u``.
    order : int, optional
        State dimension ``n``; by default chosen from the singular values by :func:`select_order`.
        Must satisfy ``1 <= n <= (block_rows - 1) * l`` so that ``Gamma_{i-1}`` can have rank ``n``.
    block_rows : int, default 20
        ``i`` of eq. 12, the number of block rows of the past and the future Hankel matrices; must be
        at least 2 and, for a system of order ``n``, larger than ``n / l``.
    order_rule : {"floor_gap", "midpoint", "gap"}, keyword-only
        How the order is chosen when ``order`` is None (see :func:`select_order`).
    max_order, min_order : int, optional, keyword-only
        Bounds of the automatic order search (see :func:`select_order`); ``max_order`` defaults to
        ``min((block_rows - 1) * l, 30)``, ``min_order`` to 1.
    feedthrough : bool, default True, keyword-only
        Estimate ``D``; with False, ``D = 0`` as in eq. 9 of the paper.
    stabilize : bool, default True, keyword-only
        Reflect eigenvalues of ``A`` that lie outside the unit circle (step 5 of the module notes).
    method : {"auto", "gram", "ridge", "qr"}, keyword-only
        How the LQ factor is computed: the Gram matrix, then the ridged Gram matrix, then Householder
        (``"auto"``), or one route forced.  ``"gram"`` and ``"ridge"`` raise ``ValueError`` when their
        Cholesky fails or is too ill-conditioned.
    weighting : {"auto", "cva", "moesp", "predictor"}, default "auto", keyword-only
        How ``A`` and ``C`` are estimated (steps 4-5b of the module notes): from ``Gamma_i``, the SVD of
        the projection with the left weight of canonical variates (``"cva"``) or ``W1 = I``
        (``"moesp"``: the model of this function before issue 16, eq. 16 of the paper applied to the
        weighted ``T``); by the predictor-based route (``"predictor"``); or the predictor route when
        the outputs are noisy in every direction and ``W1 = I`` when they are numerically
        deterministic, as low-passed positions are (``"auto"``).  The order evidence is the same for
        all; the result's ``weighting`` says which was used.

    Returns
    -------
    N4SIDResult
        The model, its singular values, the order and the block rows used.

    Raises
    ------
    ValueError
        Non-finite or non-numeric data, arrays that are not 2-D, ``u`` and ``y`` of different lengths,
        an all-zero channel, a recording too short for ``block_rows``, an out-of-range ``order`` or
        ``block_rows``, an unknown option value.
    TypeError
        Non-integer ``order``/``block_rows``/``max_order``, or an unknown keyword argument.

    Examples
    --------
    >>> model = n4sid(u, y)                      # doctest: +SKIP
    >>> model.order, model.A.shape               # doctest: +SKIP
    (4, (4, 4))
    """
    u_arr = _as_signal(u, "u")
    y_arr = _as_signal(y, "y")
    # More channels than samples is almost surely a transposed array.
    hint = (
        " (arrays are (samples, channels); were they passed transposed?)"
        if u_arr.shape[0] < u_arr.shape[1] or y_arr.shape[0] < y_arr.shape[1]
        else ""
    )
    if u_arr.shape[0] != y_arr.shape[0]:
        raise ValueError(
            f"u and y must have the same number of samples; got u with {u_arr.shape[0]} and "
            f"y with {y_arr.shape[0]}{hint}"
        )
    n_samples, m = u_arr.shape
    l = y_arr.shape[1]
    i = _check_int(block_rows, "block_rows")
    if i < 2:
        raise ValueError(f"block_rows must be >= 2; got {i}")
    need = minimum_samples(m, l, i)
    if n_samples < need:
        raise ValueError(
            f"recording too short for block_rows={i}: N4SID with {m} inputs and {l} outputs needs at "
            f"least {need} samples (2*i*(m+l+1)-1); got {n_samples}{hint}"
        )
    n_max = (i - 1) * l
    if order is not None:
        order = _check_int(order, "order")
        if not 1 <= order <= n_max:
            raise ValueError(
                f"order must be between 1 and (block_rows-1)*l = {n_max} for block_rows={i} and {l} "
                f"outputs; got {order}"
            )
    if order_rule not in ("floor_gap", "midpoint", "gap"):
        raise ValueError(f"order_rule must be 'floor_gap', 'midpoint' or 'gap'; got {order_rule!r}")
    if max_order is None:
        auto_max = min(n_max, 30)
    else:
        auto_max = _check_int(max_order, "max_order")
        if not 1 <= auto_max <= n_max:
            raise ValueError(f"max_order must be between 1 and {n_max}; got {auto_max}")
    if method not in ("auto", "gram", "ridge", "qr"):
        raise ValueError(f"method must be 'auto', 'gram', 'ridge' or 'qr'; got {method!r}")
    if weighting not in ("auto", "cva", "moesp", "predictor"):
        raise ValueError(f"weighting must be 'auto', 'cva', 'moesp' or 'predictor'; got {weighting!r}")

    # Step 1: scale every channel to unit RMS (undone at the end).
    su = np.sqrt(np.mean(u_arr * u_arr, axis=0))
    sy = np.sqrt(np.mean(y_arr * y_arr, axis=0))
    for name, scale in (("u", su), ("y", sy)):
        zero = np.flatnonzero(scale == 0.0)
        if zero.size:
            raise ValueError(f"{name} channel {int(zero[0])} is identically zero; it carries no information")
    z = np.empty((n_samples, m + l))
    np.divide(u_arr, su, out=z[:, :m])
    np.divide(y_arr, sy, out=z[:, m:])
    del u_arr, y_arr

    # Step 2: L of the LQ factorisation H = L Q^T, rows ordered [Uf; Up; Yp; Yf].
    two_i = 2 * i
    perm = _hankel_order(m, l, i)
    r_upper, used, gram = None, "gram", None
    if method in ("auto", "gram", "ridge"):
        j_cols = n_samples - two_i + 1
        gram = _gram(z, two_i)[np.ix_(perm, perm)] / j_cols
        if method != "ridge":
            r_upper = _r_from_gram(z, two_i, perm, gram)
        if r_upper is None and method in ("auto", "ridge"):
            r_upper, used = _r_from_gram(z, two_i, perm, gram, ridge=GRAM_RIDGE), "ridge"
        if used != "gram":
            gram = None  # the predictor route (step 5) then uses L L^T, ridge or Householder
    if r_upper is None:
        if method in ("gram", "ridge"):
            raise ValueError(
                "the Gram matrix of the block Hankel matrix is not positive definite or too ill-conditioned "
                f"(cond > {GRAM_COND_LIMIT:.0e}); use method='qr' or 'auto'"
            )
        r_upper = _r_from_qr(z, two_i, perm)
        used = "qr"
    del z
    lo = r_upper.T

    mi, li = m * i, l * i
    k0 = 2 * mi + li  # rows of [Uf; Up; Yp]
    y_ii = lo[k0 : k0 + l]
    # Step 3: orthogonal projections (eqs. 13, 17-18) as coefficient matrices on Q^T.
    z_i = lo[k0:].copy()
    z_i[:, k0:] = 0.0
    z_ip1 = lo[k0 + l :].copy()
    z_ip1[:, k0 + l :] = 0.0
    # Step 4: SVD of the weighted oblique projection, eq. 15: O_i Pi_{Uf-perp} = L32 Q2^T.  Its singular
    # values are the order evidence under either weighting (the order rule was tuned on them).
    l32 = lo[k0:, mi:k0]
    u_svd, sv, _ = np.linalg.svd(l32, full_matrices=False)
    n = order if order is not None else select_order(sv, rule=order_rule, max_order=auto_max, min_order=min(min_order, auto_max))
    used_weighting = weighting
    if weighting in ("auto", "cva"):
        # W1 = (Y_f Pi_{Uf-perp} Y_f^T)^{-1/2}, with Y_f Pi_{Uf-perp} = [L32 L33] [Q2; Q3]^T.
        y_perp = lo[k0:, mi:]
        ev, vec = np.linalg.eigh(y_perp @ y_perp.T)
        if weighting == "auto":
            used_weighting = "predictor" if ev[0] >= CVA_MIN_EIGENVALUE_RATIO * ev[-1] else "moesp"
    if used_weighting == "predictor":
        # Step 5b: A and C by the predictor-based route, from the Gram matrix in interleaved row order.
        where = np.empty_like(perm)
        where[perm] = np.arange(perm.size)
        a, c, truncation = _predictor_a_c(lo @ lo.T if gram is None else gram, where, m, l, i, n)
        if weighting == "auto" and not truncation < PREDICTOR_MAX_TRUNCATION:
            used_weighting = "cva"  # a slow predictor: the VARX is biased, CVA is not (step 5b)
    if used_weighting != "predictor":
        if used_weighting == "cva":
            w_sqrt, w_inv_sqrt = _sqrt_and_inverse_sqrt(ev, vec)
            u_w, s_w, _ = np.linalg.svd(w_inv_sqrt @ l32, full_matrices=False)
            gamma = w_sqrt @ (u_w[:, :n] * np.sqrt(s_w[:n]))  # eq. 16 through W1^{-1}
        else:
            gamma = u_svd[:, :n] * np.sqrt(sv[:n])  # eq. 16
        # Step 5: A and C from the shift invariance of Gamma_i (eq. 10): Gamma_{i-1} A = Gamma_i without its
        # first block row, in the least-squares sense; C is the first block row.
        a = np.linalg.lstsq(gamma[:-l], gamma[l:], rcond=None)[0]
        c = gamma[:l].copy()
    reflected = 0
    if stabilize:
        a, reflected = reflect_unstable_poles(a)

    # Step 6: B and D by least squares on the residual of eq. 20 with Gamma rebuilt from (A, C).
    gamma = _observability(a, c, i)
    g_pinv = np.linalg.pinv(gamma)
    gm_pinv = np.linalg.pinv(gamma[:-l])
    x_i = g_pinv @ z_i
    x_ip1 = gm_pinv @ z_ip1
    target = np.vstack([x_ip1 - a @ x_i, y_ii - c @ x_i])  # (n+l, r)
    # H_i's first block column is M [D; B] with M = blkdiag(I_l, Gamma_{i-1}) (eq. 11).
    big_m = np.zeros((li, l + n))
    big_m[:l, :l] = np.eye(l)
    big_m[l:, l:] = gamma[:-l]
    ag = a @ g_pinv
    cg = c @ g_pinv
    n_ops = []
    for k in range(i):  # block column k of H_i: M shifted down by k block rows
        shifted = np.zeros((li, l + n))
        shifted[k * l :] = big_m[: li - k * l]
        top = -ag @ shifted
        bottom = -cg @ shifted
        if k == 0:
            top[:, l:] += np.eye(n)  # the B of [B, Gamma_{i-1}^+ H_{i-1}]
            bottom[:, :l] += np.eye(l)  # the D of [D, 0]
        else:
            prev = np.zeros((li, l + n))
            prev[(k - 1) * l :] = big_m[: li - (k - 1) * l]
            top += gm_pinv @ prev[: li - l]  # block column k-1 of H_{i-1}
        n_ops.append(np.vstack([top, bottom]))
    unknown = slice(0, l + n) if feedthrough else slice(l, l + n)
    # Only the first m*i columns of the coefficient space involve U_f; fit there, vec() column-major.
    design = sum(
        np.kron(lo[k * m : (k + 1) * m, :mi].T, n_ops[k][:, unknown]) for k in range(i)
    )
    coef = np.linalg.lstsq(design, target[:, :mi].ravel(order="F"), rcond=None)[0]
    db = np.zeros((l + n, m))
    db[unknown] = coef.reshape(-1, m, order="F")
    d = db[:l]
    b = db[l:]
    # Step 7: residuals and eq. 24.
    rho = target.copy()
    for k in range(i):
        rho[:, :mi] -= n_ops[k] @ db @ lo[k * m : (k + 1) * m, :mi]
    cov = rho @ rho.T
    cov = 0.5 * (cov + cov.T)

    # Undo the channel scaling of step 1.
    b = b / su
    c = c * sy[:, None]
    d = d * sy[:, None] / su
    q = cov[:n, :n]
    s = cov[:n, n:] * sy
    r = cov[n:, n:] * np.outer(sy, sy)
    return N4SIDResult(
        A=_freeze(a),
        B=_freeze(b),
        C=_freeze(c),
        D=_freeze(d),
        Q=_freeze(q),
        R=_freeze(r),
        S=_freeze(s),
        singular_values=_freeze(sv),
        order=int(n),
        block_rows=i,
        method=used,
        reflected_poles=reflected,
        weighting=used_weighting,
    )


def simulation_input_matrices(
    a: ArrayLike, c: ArrayLike, inputs: list[ArrayLike], outputs: list[ArrayLike], *, feedthrough: bool = True
) -> tuple[FloatArray, FloatArray]:
    """``B`` and ``D`` that minimise the open-loop *simulation* error for given ``A`` and ``C``.

    N4SID's ``B`` and ``D`` (eqs. 21-22) make the best one-step *predictor* together with the noise
    model; a decoder that runs the model open loop from zero state, as the paper's does, is better
    served by the ``B, D`` minimising ``sum_k |y_k - C x_k - D u_k|^2`` with
    ``x_{k+1} = A x_k + B u_k, x_0 = 0`` over the training recordings.  That error is linear in
    ``(B, D)``: the regressor of ``B[i, j]`` is the output of ``(A, e_i, C)`` driven by input ``j``
    alone, so the problem is one linear least-squares fit (the "simulation focus" of subspace
    toolboxes).  Each recording starts from zero state.

    Parameters
    ----------
    a, c : array_like
        ``A`` (n, n) and ``C`` (l, n), e.g. from :func:`n4sid`.
    inputs, outputs : list of array_like
        Per recording, ``u`` (N_r, m) and ``y`` (N_r, l).
    feedthrough : bool
        Estimate ``D`` (else ``D = 0``).

    Returns
    -------
    (B, D) : ndarray (n, m), ndarray (l, m)
    """
    from shared.decoding import StateSpaceDecoder

    a = np.asarray(a, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    n, l = a.shape[0], c.shape[0]
    if not inputs or len(inputs) != len(outputs):
        raise ValueError(f"need as many output as input recordings, at least one; got {len(inputs)} and {len(outputs)}")
    m = np.asarray(inputs[0]).shape[1]
    # All n*m regressors in one simulation: block (i, j) is a copy of (A, e_i, C) fed by input j.
    a_big = np.kron(np.eye(n * m), a)
    b_big = np.zeros((n * n * m, m))
    c_big = np.kron(np.eye(n * m), c)
    for j in range(m):
        for i in range(n):
            b_big[(j * n + i) * n + i, j] = 1.0
    sim = StateSpaceDecoder(a_big, b_big, c_big, np.zeros((l * n * m, m)), chunk=32)
    k_b, k_d = n * m, (m * l if feedthrough else 0)
    gram = np.zeros((k_b + k_d, k_b + k_d))
    rhs = np.zeros(k_b + k_d)
    for u, y in zip(inputs, outputs):
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != m or y.shape != (u.shape[0], l):
            raise ValueError(f"recording of inputs {u.shape} and outputs {y.shape}; expected (N, {m}) and (N, {l})")
        sim.reset()
        resp = sim.process(u).reshape(u.shape[0], m, n, l)  # [k, j, i, r]: output r of B[i, j]'s regressor
        # Normal equations, accumulated per output r (the regressors of output r only touch y[:, r]).
        for r in range(l):
            phi = resp[:, :, :, r].transpose(0, 2, 1).reshape(u.shape[0], n * m)  # columns i*m + j
            if feedthrough:  # D[r, j]'s regressor is u_j on output r: columns k_b + j*l + r
                full = np.zeros((u.shape[0], k_b + k_d))
                full[:, :k_b] = phi
                full[:, k_b + r::l] = u
            else:
                full = phi
            gram += full.T @ full
            rhs += full.T @ y[:, r]
    # Columns scaled to unit norm before solving: the Gram matrix is small, its conditioning is what
    # matters (slow poles make the B regressors nearly collinear).
    scale = np.sqrt(np.maximum(np.diag(gram), np.finfo(np.float64).tiny))
    theta = np.linalg.lstsq(gram / np.outer(scale, scale), rhs / scale, rcond=None)[0] / scale
    b = theta[: n * m].reshape(n, m)
    d = theta[n * m:].reshape(m, l).T if feedthrough else np.zeros((l, m))
    # C-contiguous like arrays read back from a model file, so BLAS rounds decoding identically.
    return np.ascontiguousarray(b), np.ascontiguousarray(d)
