"""The live view as a process: bus messages in, Foxglove's WebSocket protocol out.

A router, ``python -m services.liveview`` and this test's own publishers (real Zenoh); a WebSocket
client speaking Foxglove's protocol (``foxglove.sdk.v1``: JSON ``serverInfo``/``advertise``, JSON
``subscribe``, binary message frames ``0x01 | subscription id u32 | log time u64 | payload``) checks
the advertised channels and the decimated values that come out.
"""

from __future__ import annotations

import asyncio
import base64
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets  # the test extra installs it: a missing one is an error, not a skip

from services.liveview.view import TOPICS  # noqa: E402
from shared import keys, messages  # noqa: E402
from shared.service import Service, load_config, query_health, wait_for_services  # noqa: E402
from tests.helpers import free_port as _free_port

ROOT = Path(__file__).resolve().parents[2]
FACTOR = 10
N_EEG = 4


def _publish(svc: Service, stop: threading.Event, errors: list[BaseException], progress: threading.Condition,
             sent: list[int]) -> None:
    try:
        _publish_until(svc, stop, progress, sent)
    except BaseException as exc:  # reported by the test, not lost in the thread
        errors.append(exc)


def _publish_until(svc: Service, stop: threading.Event, progress: threading.Condition, sent: list[int]) -> None:
    """500 Hz of EEG (channel c of sample k holds k + 100 c), tracker, decoded positions and joint states."""
    site = svc.site
    eeg = svc.publisher(keys.eeg_raw(site), messages.EegBlock)
    tracker = svc.publisher(keys.tracker_raw(site), messages.TrackerBlock)
    decoded = svc.publisher(keys.decoder_position(site), messages.DecodedPosition)
    joints = svc.publisher(keys.robot_joint_state(site), messages.JointState)
    info = svc.publisher(keys.stream_info(site, "eeg"), messages.StreamInfo)
    description = messages.stream_info(messages.EegBlock, ["Fp1", "Fp2", "O1", "O2"], sample_rate_hz=500.0)
    offsets = 100.0 * np.arange(N_EEG)
    start = time.perf_counter()
    k = 0
    while not stop.is_set():
        delay = start + k * 0.002 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        now = time.time_ns()
        if k % 250 == 0:  # as acquisition does, for receivers that join late
            info.put(description)
        eeg.put(messages.sample_block(messages.EegBlock, k + offsets, sample_index=k, acq_time_ns=now))
        tracker.put(messages.sample_block(messages.TrackerBlock, [0.001 * k, 0.2, 0.3], sample_index=k, acq_time_ns=now))
        pos = messages.DecodedPosition(x_m=0.001 * k, y_m=0.2, z_m=0.3, model_version="m1")
        pos.header.sample_index, pos.header.acq_time_ns = k, now
        decoded.put(pos)
        if k % 5 == 0:
            js = messages.JointState()
            js.position_rad.extend([0.1] * 7)
            js.velocity_rad_s.extend([0.0] * 7)
            js.header.sample_index, js.header.acq_time_ns = k, now
            joints.put(js)
        k += 1
        with progress:
            sent[0] = k
            progress.notify_all()


async def _watch(port: int, seconds: float) -> tuple[dict, dict[str, list[tuple[int, bytes]]]]:
    """Connect, check the handshake, subscribe to every advertised channel; frames per topic."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo", info
        channels: dict[int, dict] = {}
        deadline = time.monotonic() + 10
        while not set(TOPICS) <= {c["topic"] for c in channels.values()}:
            assert time.monotonic() < deadline, f"advertised only {sorted(c['topic'] for c in channels.values())}"
            msg = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["id"]: c for c in json.loads(msg)["channels"]})
        subs = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
        by_sub = {s["id"]: channels[s["channelId"]]["topic"] for s in subs}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        frames: dict[str, list[tuple[int, bytes]]] = {}
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), max(0.05, end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(msg, bytes) and msg[0] == 0x01:
                sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                frames.setdefault(by_sub[sub_id], []).append((log_time, msg[13:]))
            elif isinstance(msg, str) and json.loads(msg)["op"] == "advertise":  # a channel made later
                new = [{"id": len(by_sub) + i, "channelId": c["id"]} for i, c in enumerate(json.loads(msg)["channels"])]
                for sub, c in zip(new, json.loads(msg)["channels"]):
                    channels[c["id"]] = c
                    by_sub[sub["id"]] = c["topic"]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        return {c["topic"]: c for c in channels.values()}, frames


def test_liveview_serves_decimated_streams_to_a_foxglove_client(tmp_path):
    bus_port, ws_port = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{bus_port}"
    logs = open(tmp_path / "procs.log", "w")
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint], cwd=ROOT,
                              stdout=logs, stderr=logs)
    view = subprocess.Popen([sys.executable, "-m", "services.cli", "liveview", "--mode", "peer", "--connect", endpoint,
                             "--port", str(ws_port), "--decimate", str(FACTOR)], cwd=ROOT, stdout=logs, stderr=logs)
    stop = threading.Event()
    try:
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [endpoint]}, environ={})
        with Service("tester", config) as svc:
            svc.ready()
            wait_for_services(svc.session, svc.site, ["liveview"], timeout=60)
            errors: list[BaseException] = []
            progress, sent = threading.Condition(), [0]
            publisher = threading.Thread(target=_publish, args=(svc, stop, errors, progress, sent), daemon=True)
            publisher.start()
            try:
                # Nobody watches yet: a second of EEG goes by and the live view takes none of it.
                with progress:
                    assert progress.wait_for(lambda: sent[0] >= 500 or errors, timeout=30), "publisher stalled"
                unwatched = query_health(svc.session, svc.site, "liveview")
                channels, frames = asyncio.run(_watch(ws_port, seconds=3.0))
                # The client has gone: the view lets go of the streams again (within a few ticks).
                deadline = time.monotonic() + 10
                while True:
                    health = query_health(svc.session, svc.site, "liveview")
                    if {c.name: c.value for c in health.counters}.get("watched_streams") == 0 or time.monotonic() > deadline:
                        break
                    time.sleep(0.1)
            finally:
                stop.set()
                publisher.join(10)
            assert not errors, errors
    finally:
        for p in (view, router):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = [p.wait(timeout=20) for p in (view, router)]
        logs.close()
    assert codes == [0, 0], (codes, (tmp_path / "procs.log").read_text()[-3000:])

    # Advertised: every topic, the neurogaze ones with the bus schema itself (protobuf descriptors).
    raw = channels["/eeg/raw"]
    assert raw["encoding"] == "protobuf" and raw["schemaName"] == "neurogaze.v1.EegBlock"
    assert base64.b64decode(raw["schema"]) == messages.file_descriptor_set()
    assert channels["/robot/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/robot/joints"]["schemaName"] == "foxglove.JointStates"
    assert "/eeg/info" in channels

    # /eeg/raw: one point per FACTOR samples, the mean of the run that ends at its sample index.
    points = [messages.decode(messages.EegBlock, payload) for _, payload in frames["/eeg/raw"]]
    assert len(points) >= 20, len(points)
    for p in points:
        k = p.header.sample_index
        assert k % FACTOR == FACTOR - 1  # runs aligned on the stream's first sample, none mixing a gap
        expected = (k - (FACTOR - 1) / 2) + 100.0 * np.arange(N_EEG)
        np.testing.assert_allclose(messages.block_array(p)[0], expected, rtol=0, atol=1e-9)
    assert all(t == p.header.acq_time_ns for (t, _), p in zip(frames["/eeg/raw"], points))  # log time = acquisition
    # Filtered (eqs. 1-4): common-average referenced, so every point sums to zero over channels.
    filtered = [messages.block_array(messages.decode(messages.EegBlock, f))[0] for _, f in frames["/eeg/filtered"]]
    assert len(filtered) >= 20 and all(abs(w.sum()) < 1e-6 for w in filtered)
    decoded = [messages.decode(messages.DecodedPosition, f) for _, f in frames["/position/decoded"]]
    assert decoded and all(abs(d.x_m - 0.001 * (d.header.sample_index - 4.5)) < 1e-12 for d in decoded)
    actual = [messages.decode(messages.TrackerBlock, f) for _, f in frames["/position/actual"]]
    assert actual and all(abs(a.position_m[0] - 0.001 * (a.header.sample_index - 4.5)) < 1e-12 for a in actual)
    assert frames.get("/robot/joints") and frames.get("/robot/scene")
    info = messages.decode(messages.StreamInfo, frames["/eeg/info"][-1][1])
    assert list(info.channel_names) == ["Fp1", "Fp2", "O1", "O2"]

    # Every subscription of the live view is a ring (newest only): it never holds a publisher back.
    subscribed = [s for s in health.streams if s.direction == messages.Direction.SUBSCRIBED]
    assert subscribed and all(s.policy == "ring" for s in subscribed), [(s.key, s.policy) for s in subscribed]
    counters = {c.name: c.value for c in health.counters}
    assert counters["display_messages"] >= len(points) + len(filtered)
    # Unwatched, it had no subscription to the sample streams at all; watched, it had; left, none again.
    before = {s.key: s.messages for s in unwatched.streams if s.direction == messages.Direction.SUBSCRIBED}
    assert before.get(keys.eeg_raw("lab1"), 0) == 0 and {c.name: c.value for c in unwatched.counters}["watched_streams"] == 0
    after = {s.key: s.messages for s in subscribed}
    assert after[keys.eeg_raw("lab1")] >= 3 * 500 * 0.5  # most of the 3 s watched
    assert counters["watched_streams"] == 0
