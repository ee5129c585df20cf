"""The preprocessing service's logic: u_k and y_k sample by sample equal the batch pipeline's, with the
tracker arriving in blocks ahead of the signal samples it labels (issue 5)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.dsp import PositionInterpolator, Resampler
from shared.live.preprocess import LivePreprocessor, StreamMismatch
from shared.pipeline import FeatureExtractor, PipelineConfig, filter_positions, fit_model
from tests.recordings import make_recording


def _on_500hz(seed: int, seconds: float = 24.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    X, labels, tt, Z = make_recording(seed, seconds=seconds)
    X5 = Resampler(2048.0, 500.0, X.shape[1]).process(X)
    Z5 = PositionInterpolator(500.0, n_axes=3).process(tt, Z)
    n = min(len(X5), len(Z5))
    return X5[:n], Z5[:n], labels


@pytest.fixture(scope="module")
def fitted():
    a, b = _on_500hz(1), _on_500hz(2)
    labels = a[2]
    model = fit_model([(a[0], a[1]), (b[0], b[1])], labels, PipelineConfig())
    return model, _on_500hz(3, seconds=6.0)


def test_streaming_equals_batch_with_tracker_blocks_ahead(fitted):
    model, (X, Z, labels) = fitted
    live = LivePreprocessor()
    live.set_stream(labels[::-1])  # another channel order than the model's: mapped by label
    live.set_model(model, "v1")
    us, ys = [], []
    block = 10
    for k in range(X.shape[0]):
        if k % block == 0:  # a tracker block at its first index, ahead of the signal samples
            for j in range(k, min(k + block, Z.shape[0])):
                live.tracker(j, Z[j])
        us.append(live.features(X[k, ::-1]))
        ys.append(live.scaled_position(k))
    batch_u = FeatureExtractor(model).process(X[:, [labels.index(c) for c in model.channels]])
    np.testing.assert_allclose(np.array(us), batch_u, rtol=0, atol=1e-9)
    batch_y = model.scaler.transform(filter_positions(Z, model.config.position_filter))
    assert all(y is not None for y in ys)
    np.testing.assert_allclose(np.array(ys), batch_y, rtol=0, atol=1e-12)


def test_position_of_an_index_never_seen_is_none_and_old_ones_are_forgotten(fitted):
    model, (X, Z, labels) = fitted
    live = LivePreprocessor()
    live.set_stream(labels)
    live.set_model(model, "v1")
    for j in range(600):
        live.tracker(j, Z[j])
    assert live.scaled_position(600) is None  # not arrived yet
    assert live.scaled_position(599) is not None
    assert live.scaled_position(0) is None  # beyond the 512 kept
    live.set_model(model, "v2")  # a new model scales with its own ranges: nothing old is reused
    assert live.scaled_position(599) is None


def test_a_stream_without_the_models_channels_is_refused(fitted):
    model, (_, _, labels) = fitted
    live = LivePreprocessor()
    live.set_model(model, "v1")
    with pytest.raises(StreamMismatch, match="the model needs"):
        live.set_stream([l for l in labels if l != model.channels[0]])


def test_to_500hz_counts_source_gaps_from_the_first_block_not_from_zero():
    from shared.acquisition.block import SampleBlock, StreamInfo
    from shared.live.acquire import To500Hz

    info = StreamInfo("replay", "eeg", ("Fz", "Cz"), ("uV", "uV"), 500.0, "file:x.mcap")

    def block(first: int, n: int) -> SampleBlock:
        t = (first + np.arange(n)) / 500.0
        return SampleBlock(first_index=first, timestamps=t, data=np.zeros((n, 2)), info=info)

    conv = To500Hz(info)
    conv.feed(block(898_765_432_100, 10))  # a recording whose indices count from the epoch
    conv.feed(block(898_765_432_110, 10))
    assert conv.gaps == 0
    conv.feed(block(898_765_432_125, 10))  # five samples missing in the source
    assert conv.gaps == 5
