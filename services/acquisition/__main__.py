"""``python -m services.acquisition`` / ``neurogaze acquisition``.

Opens the configured source (``[acquisition] source``: ``synthetic`` or ``replay`` of BDF/EDF and
CSV files or of a recorded MCAP session (the same file for every stream); see
:mod:`shared.acquisition` for every source), brings each of its streams (EEG, EMG, tracker) to the
500 Hz processing clock (:class:`shared.live.acquire.To500Hz`) and publishes one message per sample
on ``eeg/raw`` and ``emg/raw`` and one per source block (20 ms) on ``tracker/raw``, with sample
index (on the 500 Hz clock, equal across streams; by default counted from the Unix epoch,
``[acquisition] index_origin``, so a restart carries on), acquisition time (wall clock when the sample left acquisition) and the current session id
(from ``session/events``).  Each stream's :class:`StreamInfo` is published at start and every second,
for subscribers that join late.  Publishers block rather than drop (nothing may be lost upstream of
the recorder).  A source that fails ends the service with a clear error and a non-zero exit code.
With the synthetic subject, each anchor on ``anchors`` that asks the eyes to move (a drift check of
``neurogaze session --drift-check-every``) is carried out: the subject moves to the point and fixates
it over the anchor's window (:meth:`~shared.acquisition.synthetic.SyntheticSource.fixate`; counted as
``drift_checks_fixated``, or ``drift_checks_too_late`` when its samples are already generated).  A
replayed or hardware source ignores anchors: the lab shows the target.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

from shared import keys, messages
from shared.acquisition.configured import open_sources
from shared.service import Service, service_main

NAME = "acquisition"
# Converted blocks a stream's reader may hold ahead of the sender (about 1.3 s of 20 ms blocks).
_MAX_QUEUED_BLOCKS = 64
_KINDS = {"eeg": messages.EegBlock, "emg": messages.EmgBlock, "tracker": messages.TrackerBlock}


def run(svc: Service, _args: Any) -> int:
    from shared.acquisition.block import SourceError
    from shared.live.acquire import To500Hz
    from shared.live.interleave import Interleaver

    site = svc.site
    cfg = svc.config.section("acquisition")
    if cfg["index_origin"] not in ("clock", "zero"):
        print(f"acquisition: error: acquisition.index_origin must be 'clock' or 'zero', got {cfg['index_origin']!r}",
              file=sys.stderr)
        return 2
    # Indices on the 500 Hz clock since the epoch: a restarted acquisition does not start again at 0
    # (which a running session would never see as new samples), it resumes after its outage.
    origin = time.time_ns() // 2_000_000 if cfg["index_origin"] == "clock" else 0
    try:
        if cfg["source"] == "replay":
            import storage.replay  # noqa: F401  (registers recorded MCAP sessions as a replay format)
        sources = open_sources(cfg, origin)
        infos = {kind: src.open() for kind, src in sources.items()}
    except (SourceError, ValueError, OSError) as exc:
        svc.log.error("cannot open the source", extra={"reason": str(exc)})
        print(f"acquisition: error: {exc}", file=sys.stderr)
        return 2
    session = {"id": ""}
    # The tracker is not on the real-time path: each block the source delivers (20 ms) goes out as
    # one message, at its first sample's index and ahead of the EEG sample of that index, so the
    # positions are at hand downstream before the signal samples they label.  Not express: Zenoh
    # sends it in one batch with the EEG sample published right after it (one network read, one
    # wake-up for both at each subscriber).  Alone it still leaves at once: Zenoh batches only
    # what is queued together.
    data_pubs = {k: svc.publisher(keys.key(site, f"{k}/raw"), _KINDS[k], express=k != "tracker") for k in sources}
    info_pubs = {k: svc.publisher(keys.stream_info(site, k), messages.StreamInfo) for k in sources}
    info_msgs = {k: messages.stream_info(_KINDS[k], list(i.channels), sample_rate_hz=500.0, source=i.source,
                                         device=i.name) for k, i in infos.items()}

    def on_event(msg: Any) -> None:
        if msg.kind == messages.EventKind.SESSION_START:
            session["id"] = msg.header.session_id
        elif msg.kind == messages.EventKind.SESSION_END:
            session["id"] = ""

    svc.subscribe(keys.session_events(site), messages.SessionEvent, on_event)
    # The synthetic subject looks where a drift check asks (every source of it shares one motion);
    # a real subject sees the target on the lab's screen or the robot, so other sources ignore anchors.
    synthetic = next((src for src in sources.values() if hasattr(src, "fixate")), None)
    if synthetic is not None:
        for counter in ("drift_checks_fixated", "drift_checks_too_late", "anchors_refused"):
            svc.stats.set(counter, 0)

        def on_anchor(msg: Any) -> None:
            move, dwell, start, end = msg.move_from_index, msg.dwell_from_index, msg.header.sample_index, msg.end_index
            if not move < dwell <= start < end:  # not a target to move to (e.g. a robot anchor) or malformed
                svc.stats.count("anchors_refused")
                svc.log.warning("anchor not followed", extra={"check_id": msg.check_id, "reason": "no move to it: "
                                f"move {move}, dwell {dwell}, anchors {start}-{end}"})
                return
            try:
                check = synthetic.fixate((msg.x_m, msg.y_m, msg.z_m), move, dwell, end, settle_s=(start - dwell) / 500.0)
            except ValueError as exc:
                svc.stats.count("anchors_refused")
                svc.log.warning("anchor not followed", extra={"check_id": msg.check_id, "reason": str(exc)})
                return
            if check is None:
                svc.stats.count("drift_checks_too_late")
                svc.log.warning("drift check too late to follow", extra={"check_id": msg.check_id, "end_index": end})
                return
            svc.stats.count("drift_checks_fixated")
            svc.log.info("fixating", extra={"check_id": msg.check_id, "point_m": [msg.x_m, msg.y_m, msg.z_m],
                                            "move_from_index": synthetic.index_at(check.move_from_s),
                                            "dwell_from_index": synthetic.index_at(check.dwell_from_s),
                                            "end_index": synthetic.index_at(check.dwell_to_s)})

        svc.subscribe(keys.anchors(site), messages.Anchor, on_anchor)
    failures: list[str] = []
    speed = float(cfg["speed"])
    # Readers (one thread per stream, blocking on its source) queue converted blocks; one sender
    # publishes them in sample-index order, every stream's sample k at once, one index every 2 ms
    # (the tracker a block at a time, see above): shared.live.interleave.
    order = [k for k in ("tracker", "emg", "eeg") if k in sources]  # the batched tracker ahead of the express ones
    merged = Interleaver(order, pace_s=1.0 / (500.0 * speed) if speed > 0 else 0.0, max_queued=_MAX_QUEUED_BLOCKS,
                         whole_blocks=("tracker",), stopping=svc.stopping)

    def read(kind: str) -> None:
        src = sources[kind]
        conv = To500Hz(infos[kind])
        try:
            while not svc.stopping.is_set():
                block = src.read(timeout=1.0)
                if block is None:
                    break
                first, rows = conv.feed(block)
                if rows.shape[0] and not merged.put(kind, first, rows):
                    break
                svc.stats.set(f"{kind}_samples", conv.n_out)
                if conv.gaps:
                    svc.stats.set(f"{kind}_source_gap_samples", conv.gaps)
        except SourceError as exc:
            failures.append(f"{kind}: {exc}")
            svc.log.error("source failed", extra={"stream": kind, "reason": str(exc)})
            svc.stop()
        finally:
            src.close()
            merged.finish(kind)

    def send() -> None:
        while (batch := merged.next()) is not None:
            for kind, index, rows in batch:
                pub = data_pubs[kind]
                if not pub.wanted:  # e.g. EMG while the model decodes EEG and no recorder runs
                    continue
                pub.put(messages.sample_block(_KINDS[kind], rows, sample_index=origin + index,
                                              acq_time_ns=time.time_ns(), session_id=session["id"]))

    readers = [threading.Thread(target=read, args=(k,), name=f"acquire {k}", daemon=True) for k in order]
    sender = threading.Thread(target=send, name="acquire send", daemon=True)

    def loop() -> None:
        for t in readers:
            t.start()
        sender.start()
        while sender.is_alive() and not svc.stopping.is_set():
            for k, pub in info_pubs.items():
                pub.put(info_msgs[k])
            sender.join(1.0)
        svc.stop()
        merged.stop()
        for t in (*readers, sender):
            t.join(5.0)

    svc.run(loop)
    if failures:
        print(f"acquisition: error: {'; '.join(failures)}", file=sys.stderr)
        return 3
    return 0


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, run, argv)


if __name__ == "__main__":
    sys.exit(main())
