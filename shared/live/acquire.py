"""The acquisition service's logic: device-rate blocks -> samples on the 500 Hz processing clock.

:class:`To500Hz` turns the :class:`~shared.acquisition.block.SampleBlock` stream of any source into
``(sample_index, row)`` pairs at 500 Hz: signal streams through :class:`shared.dsp.Resampler` (the
anti-aliasing IIR and exact-clock interpolation), the tracker through
:class:`shared.dsp.PositionInterpolator` on the block timestamps (made relative to the stream's first
sample, whatever the source's clock).  Its state is explicit and it does no I/O.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from shared.acquisition.block import SampleBlock, StreamInfo
from shared.dsp import EEG_RATE, PositionInterpolator, Resampler

__all__ = ["To500Hz"]


class To500Hz:
    """One stream on the 500 Hz clock; ``feed(block)`` returns the (first_index, rows) it completes."""

    def __init__(self, info: StreamInfo) -> None:
        self.info = info
        self.n_out = 0
        self.gaps = 0
        self._next_in: int | None = None  # the first block sets it: a replay need not start at 0
        if info.kind == "tracker":
            self._interp: PositionInterpolator | None = PositionInterpolator(EEG_RATE, n_axes=info.n_channels)
            self._resampler: Resampler | None = None
            self._t0: float | None = None
        else:
            self._interp = None
            self._resampler = Resampler(info.rate, EEG_RATE, info.n_channels)

    def feed(self, block: SampleBlock) -> tuple[int, np.ndarray]:
        if self._next_in is not None and block.first_index != self._next_in:
            self.gaps += max(0, block.first_index - self._next_in)
        self._next_in = block.next_index
        first = self.n_out
        if self._resampler is not None:
            rows = self._resampler.process(block.data)
        else:
            assert self._interp is not None
            if self._t0 is None:
                self._t0 = float(block.timestamps[0])
            rows = self._interp.process(block.timestamps - self._t0, block.data)
        self.n_out += rows.shape[0]
        return first, rows

    def rows(self, block: SampleBlock) -> Iterator[tuple[int, np.ndarray]]:
        first, rows = self.feed(block)
        for k, row in enumerate(rows):
            yield first + k, row
