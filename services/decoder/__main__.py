"""``python -m services.decoder`` / ``neurogaze decoder``.

Subscribes to features, model announcements and anchors, and publishes one :class:`DecodedPosition`
per features row.  Every model announced is kept (by version); each features message is decoded by
the model named in it, so a hot-swap happens at exactly the sample where preprocessing swapped, and
no sample is dropped: a features message naming a model whose announcement this service has not yet
parsed waits, in order, until it is (``[decoder] pending_capacity`` messages at most; both services
receive the same announcement at about the same time, so the wait is short).  With ``[decoder]
kalman = true`` the stochastic model runs as a Kalman filter (prediction only).

Anchors (``anchors``: a known point the person looks at for the samples ``header.sample_index <= k
< end_index``, e.g. a drift check of ``neurogaze session --drift-check-every``) are fused by each
model's drift state (:class:`shared.anchors.DriftState`, noise from ``[decoder] anchor_*``): the
position published is the model's output plus the drift b, which only anchor samples move, each
by the drift state's gain: a few thousandths of the anchor's error.  Each model version has its
own drift state, starting at zero: the drift is the electrodes', but what it does to the output (in
metres) is the model's, and a model fitted after the drift began has it in its own coefficients.
``y`` stays the model's raw scaled output.  At most :data:`shared.anchors.ANCHOR_CAPACITY` anchors
wait for their window (:class:`shared.anchors.AnchorWindows`); an anchor that is malformed
(:func:`shared.anchors.anchor_problem`: NaN, an empty or absurd window, a point too far) is counted
and logged, never fused.
"""

from __future__ import annotations

import sys
import threading
from collections import deque
from typing import Any

import numpy as np

from shared import keys, messages
from shared.anchors import AnchorNoise, AnchorWindows, anchor_problem
from shared.live.models import accept_announcement, follow_current_model
from shared.pipeline import OutputDecoder
from shared.service import QueuePolicy, Service, service_main

NAME = "decoder"

def run(svc: Service, _args: Any) -> int:
    site = svc.site
    cfg = svc.config.section("decoder")
    kalman = bool(cfg["kalman"])
    capacity = int(float(cfg["pending_capacity"]))
    try:
        noise = AnchorNoise(sd_m=float(cfg["anchor_sd_m"]), walk_m_per_sqrt_s=float(cfg["anchor_walk_m_per_sqrt_s"]),
                            correlation_s=float(cfg["anchor_correlation_s"]) or None,  # 0: by the model's mean removal
                            gain_sd=float(cfg["anchor_gain_sd"]))
    except (TypeError, ValueError) as exc:
        print(f"decoder: error: [decoder] anchor settings: {exc}", file=sys.stderr)
        return 2
    decoders: dict[str, OutputDecoder] = {}
    lock = threading.Lock()
    # Features whose model is not parsed here yet wait, in order, instead of blocking Zenoh's thread.
    pending: deque[Any] = deque()
    anchors = AnchorWindows()
    for counter in ("anchors_received", "anchor_samples_fused", "anchors_malformed", "anchors_missed", "anchors_dropped"):
        svc.stats.set(counter, 0)
    current = {"version": ""}
    out = svc.publisher(keys.decoder_position(site), messages.DecodedPosition)

    def decode(msg: Any, dec: OutputDecoder) -> None:
        if msg.model_version != current["version"]:
            current["version"] = msg.model_version
            svc.stats.model_version = msg.model_version
            svc.log.info("decoding with", extra={"model": msg.model_version, "sample_index": msg.header.sample_index})
        u_all, _ = messages.features_arrays(msg)
        if u_all.shape[1] != dec.n_inputs:
            svc.stats.count("wrong_input_count")
            return
        h = msg.header
        if dec.next_k < 0:
            dec.next_k = h.sample_index  # the drift state starts at this model's first sample
        for row, u in enumerate(u_all):
            k = h.sample_index + row
            y = dec.scaled(u)
            z = dec.position(y)
            if k >= anchors.next_start:  # the only cost of anchors while none is due
                z = fuse(k, dec, y, z)
            p = messages.DecodedPosition(x_m=float(z[0]), y_m=float(z[1]), z_m=float(z[2]), model_version=msg.model_version)
            p.y.extend(y.tolist())
            ph = p.header
            ph.sample_index = k
            ph.acq_time_ns = h.acq_time_ns
            if h.session_id:
                ph.session_id = h.session_id
            out.put(p)

    def fuse(k: int, dec: OutputDecoder, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        missed = anchors.missed
        hit = anchors.at(k)
        if anchors.missed != missed:
            svc.stats.set("anchors_missed", anchors.missed)
            svc.log.warning("anchor came after its window", extra={"sample_index": k})
        if hit is None:
            return z
        svc.stats.count("anchor_samples_fused")
        return dec.fuse(k, y, *hit)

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
            decoders.setdefault(version, OutputDecoder(model, kalman=kalman, anchor_noise=noise))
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

    def on_anchor(msg: Any) -> None:
        svc.stats.count("anchors_received")
        problem = anchor_problem(msg)
        if problem is not None:
            svc.stats.count("anchors_malformed")
            svc.log.warning("refused anchor", extra={"reason": problem, "check_id": msg.check_id})
            return
        with lock:
            anchors.add(msg.header.sample_index, msg.end_index, np.array([msg.x_m, msg.y_m, msg.z_m]),
                        msg.sd_m or None)
            svc.stats.set("anchors_dropped", anchors.dropped)
        svc.log.info("anchor", extra={"check_id": msg.check_id, "source": msg.source, "sample_index": msg.header.sample_index,
                                      "end_index": msg.end_index, "point_m": [msg.x_m, msg.y_m, msg.z_m]})

    svc.subscribe(keys.model_announce(site), messages.ModelAnnouncement, on_announce)
    svc.subscribe(keys.anchors(site), messages.Anchor, on_anchor)
    svc.subscribe(keys.features(site), messages.Features, on_features, policy=QueuePolicy.INLINE)  # the real-time path: no thread hop
    # A service (re)started mid-session asks for the model in use instead of waiting for the next one.
    return svc.run(lambda: (follow_current_model(svc, on_announce, lambda: bool(decoders)), svc.wait_stopped()))


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, run, argv)


if __name__ == "__main__":
    sys.exit(main())
