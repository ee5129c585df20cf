"""Anchors and the drift state (shared/anchors.py): the file format, dwells on the sample grid, the
Kalman filter of the output drift (streaming = batch, no jump, persistence), drift-check plans."""

from __future__ import annotations

import numpy as np
import pytest

from shared.anchors import (
    CORRELATION_S,
    DWELL_GAP_S,
    AnchorFileError,
    AnchorNoise,
    Anchors,
    DriftState,
    anchor_samples,
    drift_check_anchors,
    plan_drift_checks,
    read_anchors,
    write_anchors,
)


def test_anchor_file_round_trip_and_errors(tmp_path):
    a = Anchors(t=np.array([1.0, 1.002, 5.5]), xyz=np.array([[0.3, 0.1, -0.1]] * 2 + [[0.4, 0.0, 0.0]]),
                sd_m=np.array([np.nan] * 3))
    p = tmp_path / "anchors.csv"
    write_anchors(p, a)
    assert p.read_text().splitlines()[0] == "t,x,y,z"
    b = read_anchors(p)
    np.testing.assert_array_equal(b.t, a.t)
    np.testing.assert_array_equal(b.xyz, a.xyz)
    assert np.all(np.isnan(b.sd_m))
    with_sd = Anchors(a.t, a.xyz, np.array([0.01, 0.01, 0.05]))
    write_anchors(p, with_sd)
    np.testing.assert_array_equal(read_anchors(p).sd_m, with_sd.sd_m)
    cases = {
        "t,x,y\n1,2,3\n": "expected the header",
        "t,x,y,z\n1,2,3\n": "has 3 fields",
        "t,x,y,z\n1,2,3,abc\n": "not numeric",
        "t,x,y,z\n1,2,3,nan\n": "NaN",
        "t,x,y,z\n2,0,0,0\n1,0,0,0\n": "does not increase",
        "t,x,y,z,sd_m\n1,0,0,0,-1\n": "sd_m must be positive",
        "t,x,y,z\n-1,0,0,0\n": "before the recording",
        "": "is empty",
    }
    for text, message in cases.items():
        p.write_text(text)
        with pytest.raises(AnchorFileError, match=message):
            read_anchors(p)
    with pytest.raises(AnchorFileError, match="does not exist"):
        read_anchors(tmp_path / "missing.csv")


def test_rows_close_together_make_a_dwell_on_the_sample_grid():
    # rows at 240 Hz from 1.0 s to 2.0 s: one dwell covering samples 500..1000; a lone row at 3 s
    t = np.concatenate([np.arange(241) / 240.0 + 1.0, [3.0]])
    xyz = np.column_stack([np.linspace(0.3, 0.4, t.size), np.zeros(t.size), np.zeros(t.size)])
    Z, SD = anchor_samples(Anchors(t, xyz, np.full(t.size, np.nan)), 2000)
    have = np.flatnonzero(np.isfinite(Z[:, 0]))
    assert have[0] == 500 and have[-2] == 1000 and have[-1] == 1500
    assert np.array_equal(have[:-1], np.arange(500, 1001))  # every sample inside the dwell
    assert np.all(np.isnan(SD))
    np.testing.assert_allclose(Z[750, 0], np.interp(1.5, t, xyz[:, 0]))
    assert DWELL_GAP_S < 2.0  # the lone row stays alone
    # anchors past the end are ignored; before the first sample impossible by construction
    Z, _ = anchor_samples(Anchors(np.array([10.0]), np.zeros((1, 3)), np.array([np.nan])), 100)
    assert not np.isfinite(Z).any()


def _truth_and_decoded(n=60_000, seed=0):
    rng = np.random.default_rng(seed)
    truth = np.column_stack([0.35 + 0.1 * np.sin(np.arange(n) / 400.0 + k) for k in range(3)])
    bias = np.array([0.08, -0.05, 0.03])  # the drift a session accumulated
    noise = np.cumsum(rng.standard_normal((n, 3)), axis=0) * 2e-5
    return truth, truth + bias + noise, bias


def test_drift_state_learns_the_bias_from_dwells_keeps_it_and_never_jumps():
    truth, decoded, bias = _truth_and_decoded()
    checks = plan_drift_checks(120.0, 30.0, seed=1)
    assert len(checks) == 3
    anchors = drift_check_anchors(checks)
    A, SD = anchor_samples(anchors, truth.shape[0])
    A[np.isfinite(A[:, 0])] = truth[np.isfinite(A[:, 0])]  # the person looks exactly at the truth
    # This decoder's error is white noise, not the correlated error of a real decoder that the
    # default correlation time (8 s) allows for: each check counts as one measurement here.
    state = DriftState(AnchorNoise(correlation_s=1.0), output_sd_m=0.03)
    out = state.process(decoded, A, SD)
    correction = out - decoded
    assert state.anchors_fused == int(np.isfinite(A[:, 0]).sum())
    assert np.max(np.abs(np.diff(correction, axis=0))) < 1e-3  # under a millimetre per sample: no jump
    first = int(np.flatnonzero(np.isfinite(A[:, 0]))[0])
    assert np.all(correction[:first] == 0)  # nothing changes before the first anchor
    # after three dwells the drift is mostly removed, and it stays removed between dwells
    last = int(np.flatnonzero(np.isfinite(A[:, 0]))[-1])
    err_before = np.abs(decoded[last + 1:] - truth[last + 1:]).mean(axis=0)
    err_after = np.abs(out[last + 1:] - truth[last + 1:]).mean(axis=0)
    assert np.all(err_after < 0.5 * err_before), (err_before, err_after)
    np.testing.assert_allclose(correction[last + 1:], np.broadcast_to(correction[last + 1], correction[last + 1:].shape),
                               atol=1e-12)  # persists unchanged between anchors


def test_the_hold_gain_tells_a_decoder_that_falls_short_of_held_points_from_drift():
    # A decoder that reproduces a held point only 60 % of its way from the workspace centre, plus a
    # 4 cm drift: 30 checks spread over the workspace.  The one-state filter reads the shortfall as
    # drift; the hold gain separates the two, and the path between checks gets the drift only.
    centre = np.array([0.36, 0.04, -0.08])
    checks = plan_drift_checks(900.0, 30.0, seed=4)
    n = 900 * 500
    truth = np.tile(centre, (n, 1))
    for c in checks:
        k0, k1 = int(c.dwell_from_s * 500), int(c.dwell_to_s * 500)
        truth[k0:k1] = c.point
    drift = np.array([0.04, -0.03, 0.02])
    rng = np.random.default_rng(5)
    decoded = centre + 0.6 * (truth - centre) + drift + rng.standard_normal((n, 3)) * 0.01
    A, SD = anchor_samples(drift_check_anchors(checks), n)
    white = AnchorNoise(correlation_s=1.0)  # the decoder's error is white here (see the test above)
    one = DriftState(white, output_sd_m=0.03)
    two = DriftState(white, output_sd_m=0.03, centre=centre)
    assert not one.has_gain and two.has_gain
    assert not DriftState(AnchorNoise(gain_sd=0.0), centre=centre).has_gain
    out_one, out_two = one.process(decoded, A, SD), two.process(decoded, A, SD)
    np.testing.assert_allclose(two.b, -drift, atol=0.01)
    np.testing.assert_allclose(two.g, 0.4, atol=0.1)
    between = ~np.isfinite(A[:, 0]) & np.all(truth == centre, axis=1)
    bias_one = np.abs((out_one[between][-50_000:] - truth[between][-50_000:]).mean(axis=0))
    bias_two = np.abs((out_two[between][-50_000:] - truth[between][-50_000:]).mean(axis=0))
    assert np.all(bias_two < 0.005) and np.all(bias_one > 0.005), (bias_one, bias_two)
    with pytest.raises(ValueError, match="gain_sd"):
        AnchorNoise(gain_sd=-0.1)
    with pytest.raises(ValueError, match="centre"):
        DriftState(centre=[0.0, np.nan, 0.0])


def test_drift_state_streams_as_batch():
    truth, decoded, _ = _truth_and_decoded(n=20_000, seed=2)
    A, SD = anchor_samples(drift_check_anchors(plan_drift_checks(40.0, 10.0, seed=3)), truth.shape[0])
    A[np.isfinite(A[:, 0])] = truth[np.isfinite(A[:, 0])]
    SD[5000:5100] = 0.01
    for centre in (None, [0.3, 0.0, -0.1]):
        batch = DriftState(output_sd_m=[0.02, 0.03, 0.04], centre=centre).process(decoded, A, SD)
        s = DriftState(output_sd_m=[0.02, 0.03, 0.04], centre=centre)
        parts = [s.process(decoded[:7000], A[:7000], SD[:7000])]
        parts += [s.step(decoded[k], A[k], SD[k])[None, :] for k in range(7000, 9000)]
        parts.append(s.process(decoded[9000:], A[9000:], SD[9000:]))
        np.testing.assert_allclose(np.vstack(parts), batch, rtol=0, atol=1e-12)


def test_a_precise_anchor_weighs_more_and_bad_settings_are_refused():
    y = np.zeros((500, 3))
    A = np.full((500, 3), 0.1)
    loose = DriftState(AnchorNoise(sd_m=0.1)).process(y, A)[-1]
    tight = DriftState(AnchorNoise(sd_m=0.005)).process(y, A)[-1]
    assert np.all(tight > loose) and np.all(tight < 0.1)
    for field in ("sd_m", "walk_m_per_sqrt_s", "correlation_s", "max_speed_m_s"):
        with pytest.raises(ValueError, match=field):
            AnchorNoise(**{field: 0.0})
    with pytest.raises(ValueError, match="do not match"):
        DriftState().process(y, A[:10])


def test_the_correction_never_moves_faster_than_its_limit():
    y = np.zeros((2000, 3))
    A = np.full((2000, 3), 1.0)  # an anchor a metre away, with a precise anchor and a confident state
    out = DriftState(AnchorNoise(sd_m=0.001, max_speed_m_s=0.05), output_sd_m=0.0, initial_sd_m=1.0).process(y, A)
    step = np.abs(np.diff(out, axis=0)).max()
    assert step <= 0.05 / 500 + 1e-15 and out[-1, 0] == pytest.approx(0.05 * 2000 / 500, rel=1e-6)


def test_drift_check_plan_is_deterministic_and_inside_the_workspace():
    a = plan_drift_checks(600.0, 30.0, seed=5)
    assert a == plan_drift_checks(600.0, 30.0, seed=5) and a != plan_drift_checks(600.0, 30.0, seed=6)
    assert len(a) == 19  # at 30, 60, ..., 570 s (the last must end before 600 s)
    for c in a:
        assert c.move_from_s < c.dwell_from_s < c.anchor_from_s < c.dwell_to_s
    rows = drift_check_anchors(a)
    assert len(rows) == len(a) * 350  # 0.7 s of settled dwell at 500 Hz each
    with pytest.raises(ValueError, match="no time between"):
        plan_drift_checks(60.0, 1.0)


def test_the_error_correlation_time_follows_the_models_mean_removal():
    # Under eq. (2) the drift dominates what a check sees (1 s: each check counts as a measurement);
    # under the forgetting mean it is mostly the decoder's own error (8 s: a check is an eighth).
    assert AnchorNoise().correlation_s is None
    assert AnchorNoise().for_mean_removal("cumulative").correlation_s == CORRELATION_S["cumulative"] == 1.0
    assert AnchorNoise().for_mean_removal("exponential").correlation_s == CORRELATION_S["exponential"] == 8.0
    assert AnchorNoise(correlation_s=3.0).for_mean_removal("cumulative").correlation_s == 3.0  # given: kept
    assert DriftState().noise.correlation_s == 8.0  # no model: the default mean removal's
    from shared.dsp import MinMaxScaler
    from shared.features import PCA
    from shared.pipeline import DecoderModel, PipelineConfig, StateSpaceMatrices, drift_state_for

    for mean_removal, seconds in (("cumulative", 1.0), ("exponential", 8.0)):
        model = DecoderModel(
            config=PipelineConfig(mean_removal=mean_removal), channels=["Fp1"], selected=(0,),
            pca=PCA(np.eye(1), np.ones(1), 1.0), scaler=MinMaxScaler.fit(np.array([[0.2, -0.1, -0.3], [0.5, 0.2, 0.1]])),
            system=StateSpaceMatrices(*(np.zeros((1, 1)),) * 7, singular_values=np.zeros(1), block_rows=20))
        state = drift_state_for(model)
        assert state.noise.correlation_s == seconds and state._inflate == 500.0 * seconds
        assert drift_state_for(model, AnchorNoise(correlation_s=2.0)).noise.correlation_s == 2.0
