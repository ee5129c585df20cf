"""Live commands: one per service, ``neurogaze session`` and ``neurogaze up``.

* ``neurogaze acquisition|preprocessing|decoder|controller|simulator [flags]`` run one service (the
  same as ``python -m services.<name>``), each on any host (``--connect tcp/HOST:PORT``).
* ``neurogaze session --subject B --experiment I`` runs a session with services that are already up
  (the session conductor, :mod:`services.session`).
* ``neurogaze up`` starts a router and every service on localhost with the synthetic subject, runs a
  session, prints what happened (``--json``: one JSON object at the end), and stops them.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from services.cli import UserError
from services.cli.robot import ARM_CHOICES
from services.session.__main__ import add_session_arguments, print_recording, print_table
from services.session.conductor import SessionError, recorded, run_session
from services.session.conductor import progress as _progress

__all__ = ["register"]

SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")


def register(sub: argparse._SubParsersAction) -> None:
    for name in SERVICES:  # listed for --help; services.cli.main hands their arguments straight to the service
        p = sub.add_parser(name, help=f"run the {name} service (python -m services.{name}); all its flags apply",
                           add_help=False)
        p.set_defaults(func=_service_command(name))

    from shared.service.config import add_config_arguments

    p = sub.add_parser("session", help="run a session (calibration, fit, test) with services already running")
    add_session_arguments(p)
    add_config_arguments(p)
    p.set_defaults(func=_cmd_session)

    p = sub.add_parser("up", help="start every service on localhost with the synthetic subject and run a session")
    add_session_arguments(p)
    p.add_argument("--month", type=float, default=0.0, help="months since the subject's first session (synthetic subject)")
    p.add_argument("--seed", type=int, default=1, help="seed of the synthetic subject's recording")
    p.add_argument("--speed", type=float, default=1.0, help="acquisition pacing: 1 = real time")
    p.add_argument("--keep-logs", metavar="DIR", help="write each service's log to DIR/<service>.log")
    p.add_argument("--view", action="store_true", help="also start the live view: Foxglove on ws://127.0.0.1:8765 (display only)")
    p.add_argument("--arm", choices=ARM_CHOICES, help="the arm the controller steers and the simulator (and live "
                   "view) shows (default: [robot] arm of the configuration, pa10; see `neurogaze robot arms`)")
    p.add_argument("--lake", metavar="DIR", help="lake root the recorder writes the session's MCAP file to "
                   "(default: $NEUROGAZE_LAKE, else ~/.local/share/neurogaze/lake)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder and the catalog owner")
    p.add_argument("--realtime-priority", type=int, default=10, metavar="N",
                   help="run the five real-time services under SCHED_FIFO at N (1-99) where this user may "
                        "(root, CAP_SYS_NICE or ulimit -r); 0: the ordinary scheduler (default 10)")
    p.set_defaults(func=_cmd_up)


def _service_command(name: str):
    def run(_args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(f"services.{name}.__main__").main([]))
    return run


def _cmd_session(args: argparse.Namespace) -> int:
    from services.session.__main__ import run_args

    try:
        return run_args(args)
    except SessionError as exc:
        raise UserError(str(exc)) from None


# --------------------------------------------------------------------------------------- up

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _health_summary(svc: Any, names: list[str]) -> dict:
    from shared.service import query_health

    out = {}
    for name in names:
        try:
            h = query_health(svc.session, svc.site, name, timeout=5.0)
        except Exception as exc:  # a service that died is reported, not fatal to the report
            out[name] = {"error": str(exc)}
            continue
        out[name] = {
            "pid": h.pid, "host": h.host, "model_version": h.model_version,
            "streams": {s.key.split("/", 2)[-1] + (" (in)" if s.direction == 2 else " (out)"): {
                "messages": s.messages, "lost": s.lost, "superseded": s.superseded, "malformed": s.malformed,
                "latency_p50_ms": round(s.latency_p50_ms, 3), "latency_p99_ms": round(s.latency_p99_ms, 3),
                "acq_latency_p50_ms": round(s.acq_latency_p50_ms, 3), "acq_latency_p99_ms": round(s.acq_latency_p99_ms, 3),
                "handler_p50_ms": round(s.handler_p50_ms, 3), "handler_p99_ms": round(s.handler_p99_ms, 3),
            } for s in h.streams},
            "counters": {c.name: c.value for c in h.counters},
        }
    return out


def _cmd_up(args: argparse.Namespace) -> int:
    from shared.service import Service, load_config
    from shared.service.bus import BusError

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    python = sys.executable
    common = ["--mode", "peer", "--connect", endpoint]
    acq = ["--set", f"acquisition.subject={args.subject}", "--set", f"acquisition.experiment={args.experiment}",
           "--set", f"acquisition.seed={args.seed}", "--set", f"acquisition.month={args.month}",
           "--set", f"acquisition.speed={args.speed}"]
    commands = {"router": [python, "-m", "services.cli", "router", "--listen", endpoint]}
    scheduling = _realtime_scheduling(args.realtime_priority)
    _progress(f"scheduling of the real-time services: {scheduling['note']}")
    rt = ["--set", f"service.realtime_priority={scheduling['priority']}"]
    arm = ["--arm", args.arm] if args.arm else []  # else each reads [robot] arm of the configuration
    for name in SERVICES:
        commands[name] = [python, "-m", f"services.{name}", *common, *rt, *(acq if name == "acquisition" else []),
                          *(arm if name in ("controller", "simulator") else [])]
    if args.view:  # off by default: display only, never on the real-time path
        commands["liveview"] = [python, "-m", "services.liveview", *common, *arm]
        _progress("live view: connect Foxglove to ws://127.0.0.1:8765")
    recording = not args.no_record
    lake = None
    if recording:
        from storage.lake import LakeError, lake_from_section

        try:  # the recorder's lake: the same flag and environment resolve it (to print the report's path)
            lake = lake_from_section(load_config().section("lake"), args.lake)
        except LakeError as exc:
            raise UserError(str(exc)) from None
        lake_flag = ["--lake", args.lake] if args.lake else []
        commands["recorder"] = [python, "-m", "services.recorder", *common, *lake_flag]
        commands["catalog"] = [python, "-m", "services.catalog", *common, *lake_flag]
    services = [n for n in commands if n != "router"]
    logs_dir = Path(args.keep_logs) if args.keep_logs else None
    if logs_dir:
        logs_dir.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    log_files = []
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")

    def stop_all() -> dict[str, int | None]:
        # Upstream first, each after the one before has exited: a service whose consumers vanished
        # first could sit in a blocking put (reliable + block) until its peer's link times out.
        codes: dict[str, int | None] = {}
        for name in [n for n in commands if n != "router"] + ["router"]:
            p = procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                codes[name] = p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        for f in log_files:
            f.close()
        return codes

    report: dict[str, Any] = {"router": endpoint, "scheduling": scheduling}
    try:
        for name, cmd in commands.items():
            out = subprocess.DEVNULL
            if logs_dir:
                out = open(logs_dir / f"{name}.log", "w")
                log_files.append(out)
            procs[name] = subprocess.Popen(cmd, stdout=out, stderr=out, env=env)
        _progress(f"started router on {endpoint} and {len(services)} services: "
                  + ", ".join(f"{n} (pid {procs[n].pid})" for n in services))
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [endpoint]})
        with Service("session", config) as svc:
            watcher_stop = threading.Event()
            died: list[str] = []

            def watch() -> None:
                while not watcher_stop.wait(0.5):
                    for name, p in procs.items():
                        if p.poll() is not None and name not in died:
                            died.append(name)
                            _progress(f"service {name} exited with code {p.returncode}")

            threading.Thread(target=watch, daemon=True).start()
            try:
                report["session"] = run_session(svc, args, wait_for=tuple(services))
                if recording:
                    report["recording"] = recorded(svc, report["session"]["session_id"], args.timeout, lake)
            finally:
                report["services"] = _health_summary(svc, services)
                watcher_stop.set()
        report["exit_codes"] = stop_all()
    except (BusError, SessionError) as exc:
        stop_all()
        raise UserError(str(exc)) from None
    except BaseException:
        stop_all()
        raise
    summary = _up_summary(report)
    print_table(report["session"])
    print(f"latency, EEG sample leaving acquisition -> joint command at the simulator: "
          f"p50 {summary['latency_ms']['p50']:.2f} ms, p99 {summary['latency_ms']['p99']:.2f} ms")
    for stream, s in summary["streams"].items():
        tail = f"lost {s['lost']}" + (f"  superseded {s['superseded']} (newest only)" if "superseded" in s else "")
        print(f"  {stream:<22} sent {s['sent']:>7}  received {s['received']:>7}  {tail}")
    print_recording(summary.get("recording"), lake)
    if args.json:
        print(json.dumps({**summary, "session": report["session"]}))
    return 0


def _realtime_scheduling(priority: int) -> dict:
    """The scheduler ``up`` gives the five real-time services: ``SCHED_FIFO`` at ``priority`` if this
    user may have it (:func:`shared.realtime.fifo_refusal`), else the ordinary one."""
    from shared.realtime import fifo_refusal

    if not 0 <= priority <= 99:
        raise UserError(f"--realtime-priority must be 0 (off) to 99, got {priority}")
    if priority == 0:
        return {"policy": "ordinary", "priority": 0, "note": "ordinary scheduler (--realtime-priority 0)"}
    refused = fifo_refusal(priority)
    if refused is not None:
        return {"policy": "ordinary", "priority": 0,
                "note": f"ordinary scheduler: SCHED_FIFO {priority} refused ({refused}; it needs root, "
                        "CAP_SYS_NICE or `ulimit -r` of at least the priority)"}
    return {"policy": "SCHED_FIFO", "priority": priority, "note": f"SCHED_FIFO at priority {priority}"}


def _up_summary(report: dict) -> dict:
    """The JSON object of ``up``: services, per-stream counts, latency, metrics."""
    services = report["services"]
    signal = f"{report.get('session', {}).get('inputs', 'eeg')}/raw"  # the stream preprocessing decodes
    pairs = {
        signal: ("acquisition", "preprocessing"),
        "tracker/raw": ("acquisition", "preprocessing"),
        "features": ("preprocessing", "decoder"),
        "decoder/position": ("decoder", "controller"),
        "robot/command": ("controller", "simulator"),
        "robot/joint_state": ("simulator", "controller"),
    }
    streams = {}
    for stream, (pub, sub) in pairs.items():
        sent = services.get(pub, {}).get("streams", {}).get(f"{stream} (out)", {})
        got = services.get(sub, {}).get("streams", {}).get(f"{stream} (in)", {})
        if sent or got:
            entry = {"sent": sent.get("messages", 0), "received": got.get("messages", 0)}
            # Every stream of the chain is reliable + block, so a gap is a loss, except where the
            # consumer keeps the newest only (the controller's joint states, a ring of one): there a
            # state that a newer one replaced before it was read is superseded, by design.
            entry["lost"] = got.get("lost", 0)
            if got.get("superseded"):
                entry["superseded"] = got["superseded"]
            streams[stream] = entry
    cmd = services.get("simulator", {}).get("streams", {}).get("robot/command (in)", {})
    # Where the time goes, hop by hop along the real-time path: acquisition stamp -> receipt at each
    # service, the last hop alone (publisher's send -> receipt) and the service's own handler.
    hops = {}
    for stream, at in ((signal, "preprocessing"), ("features", "decoder"), ("decoder/position", "controller"),
                       ("robot/command", "simulator")):
        got = services.get(at, {}).get("streams", {}).get(f"{stream} (in)", {})
        if got:
            hops[stream] = {"at": at, **{f"{name}_{q}_ms": got[f"{field}_{q}_ms"]
                                         for name, field in (("acq", "acq_latency"), ("hop", "latency"), ("handler", "handler"))
                                         for q in ("p50", "p99")}}
    return {
        "router": report["router"],
        "arm": report.get("session", {}).get("arm"),
        "scheduling": report.get("scheduling"),
        "services": {n: {"pid": s.get("pid"), "host": s.get("host"), "model_version": s.get("model_version"),
                         **({"error": s["error"]} if "error" in s else {})} for n, s in services.items()},
        "streams": streams,
        "latency_ms": {"p50": cmd.get("acq_latency_p50_ms", float("nan")), "p99": cmd.get("acq_latency_p99_ms", float("nan")),
                       "from": "eeg/raw at acquisition", "to": "robot/command at the simulator", "hops": hops},
        "metrics": {k: report["session"]["test"][k] for k in ("cc", "rmse_cm", "window_rmse_cm", "lag_ms", "reference", "raw")
                    if k in report["session"].get("test", {})},
        "recording": report.get("recording"),
        "exit_codes": report.get("exit_codes", {}),
    }
