"""Helpers of the access-control tests: a real router process with a host's rendered configuration,
and real Zenoh client sessions holding a given certificate (or none)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from shared import keys, messages

ROOT = Path(__file__).resolve().parents[2]
SITE = "lab1"


def key(stream: str) -> str:
    return stream if stream.startswith(("neurogaze/", "**")) else f"neurogaze/{SITE}/{stream}"


class Router:
    """``neurogaze router`` with a Zenoh JSON5 file, listening on ``endpoint``."""

    def __init__(self, name: str, config: dict[str, Any], folder: Path, endpoint: str) -> None:
        from shared.security.policy import to_json5

        self.path = folder / f"{name}.json5"
        self.path.write_text(to_json5(config))
        self.endpoint = endpoint
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--name", name, "--listen", endpoint,
             "--zenoh-config", str(self.path)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(60):
            self.stop()
            raise RuntimeError(f"router {name} did not start:\n{''.join(self.lines)[-2000:]}")

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            if '"event": "ready"' in line:
                self._ready.set()
        self._ready.set()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            return self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def tls_client(endpoint: str, ca: Path | None, cert: Path | None = None, key_file: Path | None = None,
               *, mode: str = "client") -> zenoh.Session:
    """A Zenoh session dialling ``endpoint`` over TLS, with ``cert`` (None: no client certificate)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "3000")
    tls: dict[str, Any] = {"verify_name_on_connect": True}
    if ca is not None:
        tls["root_ca_certificate"] = str(ca)
    if cert is not None:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key_file), enable_mtls=True)
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def role_client(endpoint: str, certs: Path, name: str) -> zenoh.Session:
    """A client holding ``certs/<name>.pem`` of the lab CA ``certs/ca.pem``."""
    return tls_client(endpoint, certs / "ca.pem", certs / f"{name}.pem", certs / f"{name}.key")


class Inbox:
    """What one session receives on some keys: (stream, tag) pairs, tag = the header's session id."""

    def __init__(self, session: zenoh.Session, streams: dict[str, Any]) -> None:
        self.got: list[tuple[str, str]] = []
        self.cond = threading.Condition()
        self.subs = [session.declare_subscriber(k, self._on) for k in streams]
        self.kinds = streams

    def _on(self, sample: Any) -> None:
        k = str(sample.key_expr)
        stream = k.split("/", 2)[2]
        kind = _KINDS.get(stream)
        tag = "?"
        if kind is not None:
            try:
                tag = messages.decode(kind, sample.payload.to_bytes(), key=k).header.session_id
            except messages.MessageError:
                tag = "malformed"
        with self.cond:
            self.got.append((stream, tag))
            self.cond.notify_all()

    def wait(self, pred: Any, timeout: float = 20.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.got), timeout)

    def count(self, stream: str, tag: str) -> int:
        with self.cond:
            return sum(1 for s, t in self.got if s == stream and t == tag)

    def tags(self, stream: str) -> set[str]:
        with self.cond:
            return {t for s, t in self.got if s == stream}


_KINDS = {row.stream: messages.message_type(row.message) for row in keys.STREAMS}


def message(stream: str, tag: str, index: int = 0) -> bytes:
    """An encoded message of ``stream``'s type tagged ``tag`` (its header's session id)."""
    import numpy as np

    kind = _KINDS[stream]
    if kind in messages.BLOCK_TYPES:
        width = 3 if kind is messages.TrackerBlock else 32
        msg = messages.sample_block(kind, np.zeros((1, width)), sample_index=index, acq_time_ns=time.time_ns(),
                                    session_id=tag)
    elif kind is messages.JointCommand:
        msg = messages.JointCommand(stop=False, reason="")
        msg.velocity_rad_s.extend([0.5] * 7)
        msg.header.session_id = tag
    elif kind is messages.SessionEvent:
        msg = messages.SessionEvent(kind=messages.EventKind.MARKER)
        msg.header.session_id = tag
    elif kind is messages.StreamInfo:
        msg = messages.stream_info(messages.EegBlock, [f"C{i}" for i in range(32)], sample_rate_hz=500.0)
        msg.header.session_id = tag
    else:
        msg = kind()
        msg.header.session_id = tag
    msg.header.sample_index = index
    return messages.encode(msg)


def publisher(session: zenoh.Session, stream: str) -> Any:
    return session.declare_publisher(key(stream), reliability=zenoh.Reliability.RELIABLE,
                                     congestion_control=zenoh.CongestionControl.BLOCK)


def wait_matching(pub: Any, timeout: float = 10.0) -> bool:
    """Whether ``pub`` learns of a matching subscriber within ``timeout`` (awaited on its listener)."""
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
    try:
        return bool(pub.matching_status.matching) or matched.wait(timeout)
    finally:
        listener.undeclare()
