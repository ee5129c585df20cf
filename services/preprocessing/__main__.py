"""``python -m services.preprocessing`` / ``neurogaze preprocessing``.

Subscribes to the raw sample stream the model in use reads (EEG until a model says otherwise; EMG
for an EMG model), the tracker, the StreamInfo of both signals and model announcements; for every
sample of that stream publishes one :class:`Features` message with u_k (eq. 7), y_k (eq. 8) when the
tracker sample of the same index is at hand, and the model version.  Nothing is computed before a
model is announced (samples are counted as ``waiting_for_model``).  Samples are handled on Zenoh's
receiving thread, in order; announcements are parsed on their own worker and take effect between
two samples (a model of the other stream from the first sample after its subscription is in place).
"""

from __future__ import annotations

import sys
import threading
from typing import Any

import numpy as np

from shared import keys, messages
from shared.live.models import accept_announcement, follow_current_model
from shared.live.preprocess import LivePreprocessor, StreamMismatch
from shared.service import QueuePolicy, Service, service_main

NAME = "preprocessing"


def run(svc: Service, _args: Any) -> int:
    site = svc.site
    state = LivePreprocessor()
    lock = threading.Lock()  # model and stream changes vs. the sample worker
    out = svc.publisher(keys.features(site), messages.Features)
    infos: dict[str, list[str]] = {}

    def on_info(msg: Any) -> None:
        stream = msg.stream
        labels = list(msg.channel_names)
        if infos.get(stream) == labels:
            return
        infos[stream] = labels
        with lock:
            if stream == (state.inputs or "eeg"):
                try:
                    state.set_stream(labels)
                except StreamMismatch as exc:
                    svc.stats.count("stream_mismatch")
                    svc.log.error("stream mismatch", extra={"stream": stream, "reason": str(exc)})
        svc.log.info("stream info", extra={"stream": stream, "channels": len(labels), "rate_hz": msg.sample_rate_hz})

    def on_announce(msg: Any) -> None:
        accepted = accept_announcement(svc, msg)
        if accepted is None:
            return
        model, version = accepted
        with lock:
            labels = infos.get(model.config.inputs)
            try:
                if labels is not None and labels != state.labels:
                    state.labels = None
                    state.set_stream(labels)
                state.set_model(model, version)
            except StreamMismatch as exc:
                svc.stats.count("stream_mismatch")
                svc.log.error("model does not fit the stream", extra={"model": version, "reason": str(exc)})
                return
            svc.stats.model_version = version
        listen_to(model.config.inputs)
        svc.log.info("model in use", extra={"model": version, "inputs": model.config.inputs,
                                            "channels": model.selected_channels, "components": model.pca.n_components})

    def on_signal(kind: str):
        def handler(msg: Any) -> None:
            with lock:
                if state.inputs is not None and state.inputs != kind:
                    return  # the model decodes the other stream
                if state.inputs is None or not state.ready():
                    svc.stats.count("waiting_for_model")
                    return
                block = messages.block_array(msg)
                if block.shape[1] != len(state.labels or ()):
                    svc.stats.count("wrong_channel_count")
                    return
                h = msg.header
                for row, sample in enumerate(block):
                    if not np.all(np.isfinite(sample)):
                        svc.stats.count("non_finite_samples")
                        continue
                    u = state.features(sample)
                    index = h.sample_index + row
                    y = state.scaled_position(index)
                    f = messages.features_message(u, y, sample_index=index, acq_time_ns=h.acq_time_ns,
                                                  session_id=h.session_id)
                    f.model_version = state.version
                    out.put(f)
        return handler

    signal_keys = {"eeg": (keys.eeg_raw(site), messages.EegBlock), "emg": (keys.emg_raw(site), messages.EmgBlock)}
    listening: dict[str, Any] = {}
    listen_lock = threading.Lock()

    def listen_to(kind: str) -> None:
        # Only the input stream of the model in use: the other would be received, decoded and
        # counted for nothing, 500 messages a second.  Outside ``lock``: undeclaring may wait for a
        # delivery in progress, and the handler takes ``lock``.
        with listen_lock:
            if kind in listening:
                return
            for other in list(listening):
                svc.unsubscribe(listening.pop(other))
            key, cls = signal_keys[kind]
            listening[kind] = svc.subscribe(key, cls, on_signal(kind), policy=QueuePolicy.INLINE)  # no thread hop
        svc.log.info("listening", extra={"stream": kind, "key": key})

    def on_tracker(msg: Any) -> None:
        block = messages.block_array(msg)
        with lock:
            for row, xyz in enumerate(block):
                state.tracker(msg.header.sample_index + row, xyz[:3])

    svc.subscribe(keys.stream_info(site, "eeg"), messages.StreamInfo, on_info)
    svc.subscribe(keys.stream_info(site, "emg"), messages.StreamInfo, on_info)
    svc.subscribe(keys.model_announce(site), messages.ModelAnnouncement, on_announce)
    svc.subscribe(keys.tracker_raw(site), messages.TrackerBlock, on_tracker, policy=QueuePolicy.INLINE)  # a short handler: no thread hop
    listen_to("eeg")  # the real-time path; until a model says otherwise
    # A service (re)started mid-session asks for the model in use instead of waiting for the next one.
    return svc.run(lambda: (follow_current_model(svc, on_announce, lambda: state.model is not None), svc.wait_stopped()))


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, run, argv)


if __name__ == "__main__":
    sys.exit(main())
