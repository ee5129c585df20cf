"""Zenoh key expressions of neurogaze: ``neurogaze/<site>/<stream>[/<detail>]``, in one table.

Data streams live under ``neurogaze/<site>/...``; each service's own keys (liveliness token, health
queryable) under ``neurogaze/<site>/@svc/<service>/...``.  A chunk starting with ``@`` is verbatim in
Zenoh: ``neurogaze/lab1/**`` never matches it, so a recorder subscribing to every stream does not
receive health replies, and ``neurogaze/lab1/@svc/*/alive`` lists every live service.  Session ids
travel in messages, never in keys (keys stay constant while sessions change).

``python -m shared.keys [--site lab1]`` prints the table as markdown for the README.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass

__all__ = [
    "ROOT",
    "KeyExprError",
    "StreamKey",
    "STREAMS",
    "SERVICE_KEYS",
    "check_site",
    "check_service",
    "key",
    "eeg_raw",
    "emg_raw",
    "tracker_raw",
    "stream_info",
    "features",
    "decoder_position",
    "robot_target",
    "robot_command",
    "robot_joint_state",
    "robot_ee_state",
    "robot_info",
    "session_events",
    "model_announce",
    "model_current",
    "anchors",
    "all_streams",
    "service_root",
    "service_alive",
    "service_health",
    "all_services_alive",
    "CATALOG_SERVICE",
    "TRAINER_PREFIX",
    "catalog_sql",
    "catalog_index",
    "catalog_registry",
    "job_updates",
    "trainer_job",
    "is_trainer",
    "markdown_table",
]

ROOT = "neurogaze"

# A site or service name is one key chunk: no '/', no wildcard or verbatim marker, nothing Zenoh refuses.
_CHUNK = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


class KeyExprError(ValueError):
    """A site, service or stream name that cannot make a neurogaze key expression."""


@dataclass(frozen=True)
class StreamKey:
    """One row of the key table."""

    stream: str  # "<stream>[/<detail>]" after the site
    message: str  # protobuf message name in neurogaze.v1
    publisher: str
    subscribers: str
    qos: str
    doc: str


_LOSSLESS = "reliable, block"

STREAMS: tuple[StreamKey, ...] = (
    StreamKey("eeg/raw", "EegBlock", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "EEG at 500 Hz, one sample per message (blocks when replaying)"),
    StreamKey("eeg/info", "StreamInfo", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "channel names, unit, rate of eeg/raw"),
    StreamKey("emg/raw", "EmgBlock", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "surface EMG at 500 Hz"),
    StreamKey("emg/info", "StreamInfo", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "channel names, unit, rate of emg/raw"),
    StreamKey("tracker/raw", "TrackerBlock", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "tracker positions Z_i at 500 Hz, one source block (about 20 ms) per message (calibration)"),
    StreamKey("tracker/info", "StreamInfo", "acquisition", "preprocessing, recorder", _LOSSLESS,
              "coordinate names, unit, rate of tracker/raw"),
    StreamKey("features", "Features", "preprocessing", "decoder, recorder", _LOSSLESS,
              "u_k (eq. 7) and, calibrating, y_k (eq. 8)"),
    StreamKey("decoder/position", "DecodedPosition", "decoder", "controller, recorder", _LOSSLESS,
              "decoded position (eq. 9, inverse of eq. 8)"),
    StreamKey("robot/target", "RobotTarget", "controller", "recorder", _LOSSLESS,
              "Z_d of eq. 25 after the workspace map"),
    StreamKey("robot/command", "JointCommand", "controller", "simulator, recorder", _LOSSLESS,
              "joint velocities q-dot of eq. 25, watchdog stop"),
    StreamKey("robot/joint_state", "JointState", "simulator", "controller, recorder", _LOSSLESS,
              "joint angles and velocities (the controller reads the newest at each command)"),
    StreamKey("robot/ee_state", "EndEffectorState", "simulator", "recorder", _LOSSLESS,
              "end-effector pose Z of eq. 25"),
    StreamKey("robot/info", "RobotInfo", "simulator", "controller, session, liveview, recorder", _LOSSLESS,
              "the arm the robot is (name, joints), at start and four times a second; a controller of another arm refuses it"),
    StreamKey("session/events", "SessionEvent", "session", "all, recorder", _LOSSLESS,
              "session, phase and trial boundaries"),
    StreamKey("model/announce", "ModelAnnouncement", "session, catalog", "decoder, recorder", _LOSSLESS,
              "a new fitted model (a session's, or a promotion); decoders hot-swap"),
    StreamKey("model/current", "ModelAnnouncement", "catalog (queryable; the session while no catalog is up)",
              "decoder, preprocessing (get)", "query",
              "the model in use (a live session's, else the active subject's current one); a service "
              "(re)started mid-session fetches it"),
    StreamKey("anchors", "Anchor", "session", "decoder, acquisition, recorder", _LOSSLESS,
              "a known point the person looks at for a window of samples (drift check); the decoder fuses it"),
)

SERVICE_KEYS: tuple[StreamKey, ...] = (
    StreamKey("@svc/<service>/alive", "(liveliness token)", "every service", "discovery", "liveliness",
              "present while the service runs; wait for it before a get"),
    StreamKey("@svc/<service>/health", "Health", "every service (queryable)", "get", "query",
              "rates, gaps, latency, model version"),
    StreamKey("@svc/catalog/sql", "JSON", "catalog (queryable)", "recorder, session, trainer, lake sql (get)", "query",
              "a read-only SQL query of the catalog"),
    StreamKey("@svc/catalog/index", "JSON", "catalog (queryable)", "recorder, lake index (get)", "query",
              "index finished session files (or the whole lake)"),
    StreamKey("@svc/catalog/registry", "JSON", "catalog (queryable)", "trainer, retrain, models (get)", "query",
              "the model registry: register, promote, jobs, scores"),
    StreamKey("@svc/catalog/jobs/<job_id>", "JSON", "catalog", "retrain, trainer", "put",
              "a retraining job's row each time its state changes"),
    StreamKey("@svc/<trainer>/job", "JSON", "each trainer (queryable)", "catalog (get)", "query",
              "a job offered to one trainer: it claims it and accepts, or refuses"),
)

_STREAM_NAMES = {row.stream for row in STREAMS}


def check_site(site: str) -> str:
    """Return ``site`` if it is one valid key chunk, else raise :class:`KeyExprError` saying why."""
    if not isinstance(site, str) or not _CHUNK.match(site):
        raise KeyExprError(
            f"site must be one key chunk of letters, digits, '_', '-', '.' (e.g. 'lab1'), got {site!r}"
        )
    return site


def check_service(service: str) -> str:
    """Return ``service`` if it is one valid key chunk, else raise :class:`KeyExprError`."""
    if not isinstance(service, str) or not _CHUNK.match(service):
        raise KeyExprError(
            f"service name must be one key chunk of letters, digits, '_', '-', '.', got {service!r}"
        )
    return service


def key(site: str, stream: str) -> str:
    """``neurogaze/<site>/<stream>`` for a stream of the table (e.g. ``key("lab1", "eeg/raw")``)."""
    if stream not in _STREAM_NAMES:
        raise KeyExprError(f"unknown stream {stream!r}; expected one of {', '.join(sorted(_STREAM_NAMES))}")
    return f"{ROOT}/{check_site(site)}/{stream}"


def eeg_raw(site: str) -> str:
    """EEG samples: ``neurogaze/<site>/eeg/raw``."""
    return key(site, "eeg/raw")


def emg_raw(site: str) -> str:
    """EMG samples: ``neurogaze/<site>/emg/raw``."""
    return key(site, "emg/raw")


def tracker_raw(site: str) -> str:
    """Tracker samples: ``neurogaze/<site>/tracker/raw``."""
    return key(site, "tracker/raw")


def stream_info(site: str, stream: str) -> str:
    """Stream header of ``'eeg'``, ``'emg'`` or ``'tracker'``: ``neurogaze/<site>/<stream>/info``."""
    return key(site, f"{stream}/info")


def features(site: str) -> str:
    """Model inputs and scaled outputs: ``neurogaze/<site>/features``."""
    return key(site, "features")


def decoder_position(site: str) -> str:
    """Decoded position: ``neurogaze/<site>/decoder/position``."""
    return key(site, "decoder/position")


def robot_target(site: str) -> str:
    """Robot target Z_d: ``neurogaze/<site>/robot/target``."""
    return key(site, "robot/target")


def robot_command(site: str) -> str:
    """Joint velocity command: ``neurogaze/<site>/robot/command``."""
    return key(site, "robot/command")


def robot_joint_state(site: str) -> str:
    """Joint state: ``neurogaze/<site>/robot/joint_state``."""
    return key(site, "robot/joint_state")


def robot_ee_state(site: str) -> str:
    """End-effector state: ``neurogaze/<site>/robot/ee_state``."""
    return key(site, "robot/ee_state")


def robot_info(site: str) -> str:
    """The arm the robot is: ``neurogaze/<site>/robot/info``."""
    return key(site, "robot/info")


def session_events(site: str) -> str:
    """Session and phase events: ``neurogaze/<site>/session/events``."""
    return key(site, "session/events")


def model_announce(site: str) -> str:
    """Model announcements: ``neurogaze/<site>/model/announce``."""
    return key(site, "model/announce")


def model_current(site: str) -> str:
    """Queryable answering the model in use: ``neurogaze/<site>/model/current``."""
    return key(site, "model/current")


def anchors(site: str) -> str:
    """Known points the person looks at (drift checks): ``neurogaze/<site>/anchors``."""
    return key(site, "anchors")


def all_streams(site: str) -> str:
    """Every data stream of a site, ``neurogaze/<site>/**`` (``@svc`` keys excluded by Zenoh)."""
    return f"{ROOT}/{check_site(site)}/**"


def service_root(site: str, service: str) -> str:
    """``neurogaze/<site>/@svc/<service>``: the prefix of a service's own keys."""
    return f"{ROOT}/{check_site(site)}/@svc/{check_service(service)}"


def service_alive(site: str, service: str) -> str:
    """Liveliness token of a service: ``neurogaze/<site>/@svc/<service>/alive``."""
    return f"{service_root(site, service)}/alive"


def service_health(site: str, service: str) -> str:
    """Health queryable of a service: ``neurogaze/<site>/@svc/<service>/health``."""
    return f"{service_root(site, service)}/health"


def all_services_alive(site: str) -> str:
    """Matches the liveliness token of every service of a site."""
    return f"{ROOT}/{check_site(site)}/@svc/*/alive"


#: The catalog owner's service name (``services.catalog``): the one DuckDB writer and registry owner.
CATALOG_SERVICE = "catalog"
#: A trainer's service name is ``trainer`` or ``trainer-<suffix>`` (``trainer_<suffix>``, ``trainer.<suffix>``).
TRAINER_PREFIX = "trainer"
_TRAINER_NAME = re.compile(r"^trainer([-_.][A-Za-z0-9_.\-]+)?$")


def catalog_sql(site: str) -> str:
    """The catalog owner's SQL queryable: ``neurogaze/<site>/@svc/catalog/sql``."""
    return f"{service_root(site, CATALOG_SERVICE)}/sql"


def catalog_index(site: str) -> str:
    """The catalog owner's indexing queryable: ``neurogaze/<site>/@svc/catalog/index``."""
    return f"{service_root(site, CATALOG_SERVICE)}/index"


def catalog_registry(site: str) -> str:
    """The registry's queryable (on the catalog owner): ``neurogaze/<site>/@svc/catalog/registry``."""
    return f"{service_root(site, CATALOG_SERVICE)}/registry"


def job_updates(site: str, job_id: str = "*") -> str:
    """A job's updates, ``neurogaze/<site>/@svc/catalog/jobs/<job_id>`` (``*``: every job)."""
    chunk = job_id if job_id == "*" else check_service(job_id)
    return f"{service_root(site, CATALOG_SERVICE)}/jobs/{chunk}"


def trainer_job(site: str, trainer: str) -> str:
    """Where a job is offered to one trainer: ``neurogaze/<site>/@svc/<trainer>/job``."""
    return f"{service_root(site, trainer)}/job"


def is_trainer(service: str) -> bool:
    """Whether a service name is a trainer's (``trainer`` or ``trainer-<suffix>``)."""
    return bool(_TRAINER_NAME.match(service))


def markdown_table(site: str = "<site>") -> str:
    """The key table as markdown (the README's table); ``site`` fills the second chunk."""
    prefix = f"{ROOT}/{site}/"
    lines = [
        "| key | message (`neurogaze.v1`) | published by | read by | QoS | what |",
        "|---|---|---|---|---|---|",
    ]
    for row in STREAMS + SERVICE_KEYS:
        lines.append(
            f"| `{prefix}{row.stream}` | {row.message} | {row.publisher} | {row.subscribers} | "
            f"{row.qos} | {row.doc} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m shared.keys", description="Print the key table.")
    parser.add_argument("--site", default="<site>", help="site name to fill in (default: <site>)")
    args = parser.parse_args(argv)
    sys.stdout.write(markdown_table(args.site))
    return 0


if __name__ == "__main__":
    sys.exit(main())
