"""``python -m services.decoder`` / ``neurogaze decoder``.

Subscribes to features and model announcements and publishes one :class:`DecodedPosition` per
features message.  Every model announced is kept (by version); each features message is decoded by
the model named in it, so a hot-swap happens at exactly the sample where preprocessing swapped, and
no sample is dropped: a features message naming a model whose announcement this service has not yet
parsed waits, in order, until it is (``[decoder] pending_capacity`` messages at most; both services
receive the same announcement at about the same time, so the wait is short).  With ``[decoder] kalman = true`` the stochastic model runs as a
Kalman filter (prediction only: no measurement stream is fused on the live path yet).
"""

from __future__ import annotations

import sys
import threading
from collections import deque
from typing import Any

import numpy as np

from shared import keys, messages
from shared.decoding import KalmanDecoder, StateSpaceDecoder
from shared.live.models import accept_announcement, follow_current_model
from shared.service import QueuePolicy, Service, service_main

NAME = "decoder"


class _Decoder:
    def __init__(self, model: Any, kalman: bool) -> None:
        s = model.system
        self.model = model
        self.core = KalmanDecoder(s.A, s.B, s.C, s.D, s.Q, s.R, s.S) if kalman else StateSpaceDecoder(s.A, s.B, s.C, s.D)
        self.m = model.pca.n_components
        self.lo = model.scaler.minimum
        self.half = (model.scaler.maximum - model.scaler.minimum) / 2.0

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = self.core.step(u)
        return y, self.lo + (y + 1.0) * self.half


def run(svc: Service, _args: Any) -> int:
    site = svc.site
    cfg = svc.config.section("decoder")
    kalman = bool(cfg["kalman"])
    capacity = int(float(cfg["pending_capacity"]))
    decoders: dict[str, _Decoder] = {}
    lock = threading.Lock()
    # Features whose model is not parsed here yet wait, in order, instead of blocking Zenoh's thread.
    pending: deque[Any] = deque()
    current = {"version": ""}
    out = svc.publisher(keys.decoder_position(site), messages.DecodedPosition)

    def decode(msg: Any, dec: _Decoder) -> None:
        if msg.model_version != current["version"]:
            current["version"] = msg.model_version
            svc.stats.model_version = msg.model_version
            svc.log.info("decoding with", extra={"model": msg.model_version, "sample_index": msg.header.sample_index})
        u_all, _ = messages.features_arrays(msg)
        if u_all.shape[1] != dec.m:
            svc.stats.count("wrong_input_count")
            return
        h = msg.header
        for row, u in enumerate(u_all):
            y, z = dec.step(u)
            p = messages.DecodedPosition(x_m=float(z[0]), y_m=float(z[1]), z_m=float(z[2]), model_version=msg.model_version)
            p.y.extend(y.tolist())
            ph = p.header
            ph.sample_index = h.sample_index + row
            ph.acq_time_ns = h.acq_time_ns
            if h.session_id:
                ph.session_id = h.session_id
            out.put(p)

    def drain() -> None:
        while pending:
            dec = decoders.get(pending[0].model_version)
            if dec is None:
                return
            decode(pending.popleft(), dec)

    def on_announce(msg: Any) -> None:
        accepted = accept_announcement(svc, msg)
        if accepted is None:
            return
        model, version = accepted
        with lock:
            decoders.setdefault(version, _Decoder(model, kalman))
            svc.log.info("model loaded", extra={"model": version, "order": model.system.order, "waiting": len(pending)})
            drain()

    def on_features(msg: Any) -> None:
        with lock:
            dec = decoders.get(msg.model_version)
            if dec is not None and not pending:
                decode(msg, dec)
                return
            pending.append(msg)
            if len(pending) > capacity:
                pending.popleft()
                svc.stats.count("unknown_model_dropped")
                svc.log.error("features for a model never announced", extra={"model": msg.model_version})

    svc.subscribe(keys.model_announce(site), messages.ModelAnnouncement, on_announce)
    svc.subscribe(keys.features(site), messages.Features, on_features, policy=QueuePolicy.INLINE)  # the real-time path: no thread hop
    # A service (re)started mid-session asks for the model in use instead of waiting for the next one.
    return svc.run(lambda: (follow_current_model(svc, on_announce, lambda: bool(decoders)), svc.wait_stopped()))


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, run, argv)


if __name__ == "__main__":
    sys.exit(main())
