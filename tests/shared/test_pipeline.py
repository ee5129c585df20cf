"""The whole decoder: fitting from recordings, streaming == batch, model file round trip."""

import numpy as np
import pytest

from tests.recordings import make_recording
from shared.dsp import EEG_RATE, Resampler, interpolate_positions
from shared.metrics import pearson_cc
from shared.model_file import ModelFileError, dumps_model, loads_model, model_to_dict, model_from_dict
from shared.pipeline import (FeatureExtractor, IdentificationMemo, PipelineConfig, PositionDecoder, filter_positions,
                             fit_model)


def _on_500hz(seed, seconds=20.0):
    X, labels, tt, tracked = make_recording(seed, seconds=seconds, rate=2048)
    X500 = Resampler(2048.0, EEG_RATE, X.shape[1]).process(X)
    Z = interpolate_positions(tt, tracked, X500.shape[0])
    return X500, Z, labels, X


@pytest.fixture(scope="module")
def fitted():
    a = _on_500hz(1)
    b = _on_500hz(2)
    model = fit_model([(a[0], a[1]), (b[0], b[1])], a[2])
    return model, _on_500hz(3, seconds=12.0)


def test_fit_selects_informative_channels_and_decodes(fitted):
    model, (X, Z, labels, _) = fitted
    assert 2 <= model.system.order <= 8
    assert len(model.selected) >= 2 and model.pca.n_components >= 1
    decoded = PositionDecoder(model).process(X)
    cc = pearson_cc(filter_positions(Z)[1000:], decoded[1000:])
    assert np.all(cc > 0.8), cc


def test_streaming_equals_batch_whole_pipeline(fitted):
    model, (X, _, _, raw) = fitted
    batch = PositionDecoder(model).process(X)
    live = PositionDecoder(model)
    stream = np.array([live.step(x) for x in X])
    np.testing.assert_allclose(stream, batch, rtol=0, atol=1e-9)
    # And from the device rate, through the resampler, in irregular blocks as acquisition delivers them.
    rs = Resampler(2048.0, EEG_RATE, raw.shape[1])
    chain = PositionDecoder(model)
    out, i, sizes = [], 0, [1, 7, 512, 41, 2048, 3]
    while i < raw.shape[0]:
        n = sizes[len(out) % len(sizes)]
        for x in rs.process(raw[i:i + n]):
            out.append(chain.step(x))
        i += n
    np.testing.assert_allclose(np.array(out), batch, rtol=0, atol=1e-9)


def test_features_stream_equals_batch(fitted):
    model, (X, _, _, _) = fitted
    np.testing.assert_allclose(
        _steps(FeatureExtractor(model), X[:3000]), FeatureExtractor(model).process(X[:3000]), rtol=0, atol=1e-9)


def _steps(stage, X):
    return np.array([stage.step(x) for x in X])


def test_kalman_fusion_improves_on_open_loop(fitted):
    model, (X, Z, _, _) = fitted
    truth = filter_positions(Z)
    open_loop = PositionDecoder(model, kalman=True).process(X)
    sparse = np.full_like(truth, np.nan)
    sparse[::25] = truth[::25]  # a tracker sample every 50 ms
    fused = PositionDecoder(model, kalman=True).process(X, sparse)
    err = lambda est: np.sqrt(np.mean((est[1000:] - truth[1000:]) ** 2))
    assert err(fused) < err(open_loop)
    np.testing.assert_allclose(open_loop, PositionDecoder(model).process(X), atol=1e-9)


def test_model_file_round_trip_is_exact(fitted):
    model, (X, _, _, _) = fitted
    again = loads_model(dumps_model(model))
    for k in ("A", "B", "C", "D", "Q", "R", "S"):
        np.testing.assert_array_equal(getattr(again.system, k), getattr(model.system, k))
    np.testing.assert_array_equal(PositionDecoder(again).process(X[:2000]), PositionDecoder(model).process(X[:2000]))
    doc = model_to_dict(model)
    doc["version"] = 99
    with pytest.raises(ModelFileError, match="version 99 is unknown"):
        model_from_dict(doc)
    with pytest.raises(ModelFileError, match="not a neurogaze model"):
        model_from_dict({"format": "something-else"})
    with pytest.raises(ModelFileError, match="not valid JSON"):
        loads_model(b"{truncated")


def test_version_1_model_files_load_with_the_papers_mean_removal(fitted):
    """A version 1 file (before the forgetting factor) decodes with eq. (2) exactly as it was fitted."""
    model, (X, _, _, _) = fitted
    doc = model_to_dict(model)
    doc["version"] = 1
    for key in ("mean_removal", "mean_time_constant_s"):
        del doc["config"][key]
    del doc["cross_validation"]
    old = model_from_dict(doc)
    assert old.config.mean_removal == "cumulative"
    assert model_from_dict(model_to_dict(model)).config.mean_removal == model.config.mean_removal
    from dataclasses import replace

    literal = replace(model, config=replace(model.config, mean_removal="cumulative"))
    np.testing.assert_array_equal(PositionDecoder(old).process(X[:3000]), PositionDecoder(literal).process(X[:3000]))
    if model.config.mean_removal != "cumulative":
        # the two agree while the forgetting factor is still 1/n (the first tau f_s samples), then part
        X = _on_500hz(4, seconds=model.config.mean_time_constant_s + 4.0)[0]
        assert not np.allclose(PositionDecoder(old).process(X), PositionDecoder(model).process(X))


def test_emg_model_fits_envelopes():
    rng = np.random.default_rng(3)
    recs = []
    for seed in (4, 5):
        _, _, tt, tracked = make_recording(seed, seconds=20.0, rate=500, n_channels=3)
        n = int(20.0 * EEG_RATE)
        Z = interpolate_positions(tt, tracked, n)
        drive = (Z - Z.mean(axis=0)) @ rng.uniform(2, 5, (3, 5)) + 1.0
        X = 200.0 + np.clip(drive, 0.05, None) * rng.standard_normal((n, 5)) * 50.0
        recs.append((X, Z))
    # The structure of an EMG fit, not its accuracy: these toy envelopes decode poorly (held-out CC
    # about 0.15), which the acceptance rule would refuse.
    model = fit_model(recs, [f"m{i}" for i in range(5)], PipelineConfig(inputs="emg"), acceptance=None)
    assert model.envelope_scale is not None and model.selection is None
    assert model.selected == (0, 1, 2, 3, 4)
    X, Z = recs[0]
    dec = PositionDecoder(model)
    np.testing.assert_allclose(_steps(dec, X[:2000]), PositionDecoder(model).process(X[:2000]), rtol=0, atol=1e-9)


def test_fit_refuses_too_short_and_single_recording():
    a = _on_500hz(1, seconds=3.0)
    for n in (1040, 1060):  # refused by the warm-up check, then by N4SID's own minimum
        with pytest.raises(ValueError, match="too short"):
            fit_model([(a[0][:n], a[1][:n]), (a[0][:n], a[1][:n])], a[2])
    with pytest.raises(ValueError, match="two training recordings"):
        fit_model([(a[0], a[1])], a[2])


def test_simulation_focus_does_not_worsen_open_loop_fit_on_training_data():
    a, b = _on_500hz(1), _on_500hz(2)
    # The paper's targets for both: the prediction focus identifies everything against the targets,
    # the simulation focus only B and D (A and C always come from the causal ones).
    sim = fit_model([(a[0], a[1]), (b[0], b[1])], a[2], PipelineConfig(targets="causal", lead="fixed"), acceptance=None)
    # N4SID's own B, D make a predictor, not an open-loop decoder: the acceptance rule may refuse it
    model = fit_model([(a[0], a[1]), (b[0], b[1])], a[2],
                      PipelineConfig(targets="causal", lead="fixed", focus="prediction", order=sim.system.order), acceptance=None)
    np.testing.assert_array_equal(sim.system.A, model.system.A)  # A and C are N4SID's either way
    err = lambda m: np.mean([(PositionDecoder(m).process(x)[1000:] - filter_positions(z)[1000:]) ** 2
                              for x, z in ((a[0], a[1]), (b[0], b[1]))])
    assert err(sim) <= err(model) * 1.0001
    assert loads_model(dumps_model(sim)).config.focus == "simulation"


def test_training_targets_causal_zero_phase_and_led():
    """Issue 16: the causal targets lag the tracker by the order-3, 3 Hz low-pass's delay; the
    zero-phase ones do not; a lead shifts them earlier by that much."""
    from shared.metrics import lag_ms
    from shared.pipeline import training_targets

    t = np.arange(20_000) / EEG_RATE
    Z = np.column_stack([0.3 + 0.1 * np.sin(2 * np.pi * f * t) for f in (0.3, 0.5, 0.7)])
    causal = training_targets(Z, PipelineConfig(targets="causal"))
    zero = training_targets(Z, PipelineConfig(targets="zero-phase"))
    led = training_targets(Z, PipelineConfig(targets="zero-phase", lead_ms=100.0))
    lag = lambda Y: np.array(list(lag_ms(Z[2000:-2000], Y[2000:-2000]).values()))  # noqa: E731
    assert np.all((lag(causal) > 90) & (lag(causal) < 125))  # ~106 ms at DC, a little more at 0.7 Hz
    assert np.all(lag(zero) == 0.0)
    assert np.all(lag(led) == -100.0)
    np.testing.assert_array_equal(causal, filter_positions(Z, PipelineConfig().position_filter))
    with pytest.raises(ValueError, match="targets"):
        PipelineConfig(targets="ahead")
    # Per axis, and negative (a delay): each column shifted on its own, the ends holding their value.
    mixed = training_targets(Z, PipelineConfig(targets="zero-phase", lead_ms=(100.0, 0.0, -40.0)))
    assert lag(mixed).tolist() == [-100.0, 0.0, 40.0]
    np.testing.assert_array_equal(mixed[:, 1], zero[:, 1])
    assert np.all(mixed[:20, 2] == zero[0, 2]) and np.all(mixed[-50:, 0] == zero[-1, 0])
    for bad in (-1500.0, float("nan"), (1.0, 2.0)):
        with pytest.raises(ValueError, match="lead_ms"):
            PipelineConfig(lead_ms=bad)
    with pytest.raises(ValueError, match="lead must be"):
        PipelineConfig(lead="later")


def test_zero_phase_targets_cancel_part_of_the_lag_on_held_out_data():
    """Issue 16: B and D fitted to the zero-phase targets (A and C still from the causal ones) make
    the decoded path trail the hand less than the paper's targets do, on held-out data."""
    a, b = _on_500hz(1), _on_500hz(2)
    recs = [(a[0], a[1]), (b[0], b[1])]
    paper = fit_model(recs, a[2], PipelineConfig(targets="causal", lead="fixed"), acceptance=None)
    ours = fit_model(recs, a[2], PipelineConfig(lead="fixed"), acceptance=None)
    assert ours.config.targets == "zero-phase"
    late = lambda m: np.mean(m.provenance["cross_validation"]["lag_ms"])  # noqa: E731
    # (this generator's signals follow the target at once: the lag left is the EEG low-pass's own)
    assert late(ours) < late(paper) - 15.0, (late(ours), late(paper))


def test_auto_lead_sets_a_lead_per_axis_from_the_held_out_lag():
    a, b = _on_500hz(1), _on_500hz(2)
    model = fit_model([(a[0], a[1]), (b[0], b[1])], a[2], PipelineConfig(lead="auto"), acceptance=None)
    passes = model.provenance["lead"]["passes"]
    assert model.config.lead == "auto" and len(passes) == 2 and passes[0]["lead_ms"] == [0.0, 0.0, 0.0]
    # The second pass led each axis by the lag the first one showed on held-out data.
    np.testing.assert_allclose(passes[1]["lead_ms"], np.clip(passes[0]["held_out_lag_ms"], -300, 300))
    assert list(model.config.lead_ms) == passes[1]["lead_ms"]
    again = loads_model(dumps_model(model))
    assert (again.config.lead, again.config.lead_ms) == ("auto", model.config.lead_ms)
    # The lead moved the targets of B and D only: the second pass handed N4SID the same features
    # and causal targets, so each system it identified (the model's, one per order and fold) was reused.
    ident = model.provenance["lead"]["identifications"]
    assert ident["reused"] == ident["run"] > 0, ident


def test_the_identification_memo_reuses_exactly_what_it_was_given_before():
    from shared.sysid import n4sid

    rng = np.random.default_rng(4)
    u = rng.standard_normal((3000, 2))
    y = np.column_stack([np.convolve(u[:, 0], [0.5, 0.3, 0.1])[:3000], u[:, 1]]) + 0.01 * rng.standard_normal((3000, 2))
    memo = IdentificationMemo()
    first = memo(u, y, order=2, block_rows=8)
    assert memo(u.copy(), y.copy(), order=2, block_rows=8) is first  # equal arrays: the kept result
    plain = n4sid(u, y, order=2, block_rows=8)
    np.testing.assert_array_equal(first.A, plain.A)
    other = y.copy()
    other[0, 0] += 1e-12  # any change of an input is identified afresh
    assert memo(u, other, order=2, block_rows=8) is not first
    assert memo(u, y, order=3, block_rows=8) is not first  # and so is any other setting
    assert (memo.runs, memo.reused) == (3, 1)


def test_the_targets_and_lead_are_in_the_model_file(fitted):
    model, _ = fitted
    a, b = _on_500hz(1), _on_500hz(2)
    led = fit_model([(a[0], a[1]), (b[0], b[1])], a[2], PipelineConfig(targets="zero-phase", lead="fixed", lead_ms=40.0),
                    acceptance=None)
    again = loads_model(dumps_model(led))
    assert (again.config.targets, again.config.lead_ms) == ("zero-phase", 40.0)
    doc = model_to_dict(model)
    del doc["config"]["targets"], doc["config"]["lead_ms"]  # a version 2 file written before issue 16
    assert (model_from_dict(doc).config.targets, model_from_dict(doc).config.lead_ms) == ("causal", 0.0)
