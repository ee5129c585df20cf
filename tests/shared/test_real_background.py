"""Real human EEG as the synthetic subject's background (``SubjectConfig.real_background``, issue 16)."""

from __future__ import annotations


import numpy as np
import pytest

from shared.synthetic import EEG_LABELS, SubjectConfig, SyntheticSubject
from shared.synthetic import real_background as rb

import spkit  # noqa: E402,F401  (a dependency of neurogaze: it carries the EEG sample; missing is an error, not a skip)



def test_the_sample_is_spkits_16_s_of_14_channel_eeg_all_on_the_biosemi_cap():
    s = rb.load_sample()
    assert s.data.shape == (2048, 14) and s.rate_hz == 128.0 and s.seconds == 16.0
    assert s.labels == rb.SAMPLE_LABELS and set(s.labels) <= set(EEG_LABELS)
    assert 30.0 < np.median(s.data.std(axis=0)) < 150.0  # microvolts, raw (with artefacts)


@pytest.mark.parametrize("rate", [500.0, 2048.0])
def test_the_loop_wraps_without_a_step_and_keeps_the_sample_at_its_rate(rate):
    loop = rb.background_loop(rb.load_sample(), rate)
    assert loop.shape == (round(15 * rate), 14)  # 16 s less the 1 s cross-fade
    np.testing.assert_allclose(loop.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(loop.mean(axis=1), 0.0, atol=1e-9)  # its own common average is gone
    step = np.abs(np.diff(np.vstack([loop, loop[:1]]), axis=0))  # the last row: the wrap, end to start
    assert np.all(step[-1] <= np.percentile(step[:-1], 99, axis=0))


@pytest.fixture(scope="module")
def pair():
    kw = dict(seed=11, experiment="I", eeg_rate=500.0)
    return (SyntheticSubject(SubjectConfig(**kw)).record(32.0),
            SyntheticSubject(SubjectConfig(**kw, real_background=True)).record(32.0))


def test_only_the_covered_channels_change_and_every_other_stream_stays(pair):
    synthetic, real = pair
    changed = np.flatnonzero(np.any(real.eeg != synthetic.eeg, axis=0))
    assert [EEG_LABELS[i] for i in changed] == sorted(rb.SAMPLE_LABELS, key=EEG_LABELS.index)
    np.testing.assert_array_equal(real.status, synthetic.status)
    np.testing.assert_array_equal(real.emg, synthetic.emg)
    np.testing.assert_array_equal(real.tracker_xyz, synthetic.tracker_xyz)


def test_the_real_background_has_the_synthetic_backgrounds_power_there():
    cfg = SubjectConfig(seed=11, experiment="I", eeg_rate=500.0, real_background=True)
    subject = SyntheticSubject(cfg)
    eeg = subject.eeg_stream()
    real = eeg.real_background
    n = 3 * real.period
    injected = real.read(n)  # a twin read of what the stream adds, before the electrode gains
    # the synthetic background it replaces, measured on a long stretch of its generators
    bg = eeg._bg.read(int(600 * eeg.rate)) @ eeg._bg_lead + eeg._alpha.read(int(600 * eeg.rate)) @ eeg._alpha_lead
    want = bg[:, real.channels].std(axis=0)
    np.testing.assert_allclose(injected.std(axis=0), want, rtol=0.15)
    # and exactly the configured RMS over whole periods (the analytic variance of the generators)
    fresh = SyntheticSubject(cfg).eeg_stream()
    np.testing.assert_allclose(np.sqrt(np.mean(fresh.real_background.read(n) ** 2, axis=0)),
                               np.sqrt(np.mean(injected**2, axis=0)), rtol=1e-12)


def test_the_real_background_is_deterministic_in_chunks_and_differs_between_seeds():
    cfg = SubjectConfig(seed=4, experiment="II", eeg_rate=500.0, real_background=True)
    batch = SyntheticSubject(cfg).record(20.0).eeg
    np.testing.assert_array_equal(SyntheticSubject(cfg).record(20.0).eeg, batch)
    s = SyntheticSubject(cfg).eeg_stream()
    chunks = np.vstack([s.read(1234), s.read(4321), s.read(10_000 - 1234 - 4321)])
    np.testing.assert_allclose(chunks, batch, rtol=0, atol=1e-9)  # as the synthetic streams (BLAS rounding)
    other = SyntheticSubject(SubjectConfig(seed=5, experiment="II", eeg_rate=500.0, real_background=True)).eeg_stream()
    assert other.real_background.offset != s.real_background.offset


def test_real_background_must_be_a_bool():
    with pytest.raises(ValueError, match="real_background must be True or False"):
        SubjectConfig(real_background="yes")


def test_a_missing_spkit_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(rb.importlib.util, "find_spec", lambda name: None)
    rb.load_sample.cache_clear()
    try:
        with pytest.raises(rb.RealBackgroundUnavailable, match="pip install spkit"):
            rb.load_sample()
    finally:
        rb.load_sample.cache_clear()


