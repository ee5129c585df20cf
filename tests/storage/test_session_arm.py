"""The session's arm in its file and the catalog (issue 18): the recorder files what the robot
announced on ``robot/info`` in the ``session`` record, the catalog indexes it as ``recordings.arm``
and ``sessions.arm``, and files from before issue 18 get the PA-10 when they hold joint states."""

from __future__ import annotations

import json

import duckdb
import pytest

from shared import messages
from shared.live.robot import robot_info
from shared.robot.arms import get_arm
from storage.catalog import Catalog, migrations
from storage.lake import Lake
from storage.mcap_reader import iter_messages, last, read_summary
from storage.mcap_writer import SessionWriter
from storage.recorder import Recorder, RecorderOptions
from storage.session_log import FORMAT, MetaRecord
from tests.storage.lake_helpers import Stamper, event

T0 = 1_735_689_600 * 10**9
E = messages.EventKind


def _info(arm: str, t_ns: int):
    msg = robot_info(get_arm(arm))
    msg.header.acq_time_ns = t_ns
    return msg


def _joint_state(i: int, n: int, sid: str = ""):
    js = messages.JointState()
    js.position_rad.extend([0.1] * n)
    js.velocity_rad_s.extend([0.0] * n)
    js.header.sample_index, js.header.acq_time_ns, js.header.session_id = i, T0 + i * 2_000_000, sid
    return js


def _record(lake: Lake, session_id: str, *, infos: list[str] = (), detail: dict | None = None,
            joints: int = 0, info_after_start: list[str] = ()) -> str:
    """A session recorded in-process: robot announcements before and after its start, joint states."""
    rec = Recorder(lake, "lab1", RecorderOptions(fsync=False, min_free_mb=0), clock_ns=lambda: T0 + 10**10)
    rec.start()
    st = Stamper()
    for k, arm in enumerate(infos):
        st.feed(rec, "robot/info", _info(arm, T0 + k))
    st.feed(rec, "session/events", event(E.SESSION_START, session_id, T0 + 10, subject="B", experiment="I",
                                          detail_json=json.dumps(detail) if detail is not None else ""))
    for k, arm in enumerate(info_after_start):
        st.feed(rec, "robot/info", _info(arm, T0 + 20 + k))
    for i in range(joints and 10):
        st.feed(rec, "robot/joint_state", _joint_state(i, joints, session_id))
    st.feed(rec, "session/events", event(E.SESSION_END, session_id, T0 + 10**9))
    path = rec.close()
    assert path is not None
    return str(path)


def test_the_arm_the_robot_announced_before_the_session_is_in_its_session_record(tmp_path):
    lake = Lake(tmp_path / "lake")
    path = _record(lake, "s1", infos=["pa10", "so101"], joints=5)
    summary = read_summary(path)
    records = summary.records("session")
    assert records[0]["arm"] == "so101" and last(records)["arm"] == "so101"  # the newest, from the first record on
    [info] = [r.message for r in iter_messages(path, ["/robot/info"])]  # kept as state: written at the open
    assert info.arm == "so101" and list(info.joint_names) == list(get_arm("so101").joints)


def test_an_arm_announced_during_the_session_updates_the_record(tmp_path):
    lake = Lake(tmp_path / "lake")
    path = _record(lake, "s2", infos=[], info_after_start=["panda", "panda"])
    records = read_summary(path).records("session")
    assert records[0]["arm"] == "" and last(records)["arm"] == "panda"
    assert len([r for r in records if r["arm"] == "panda"]) == 1  # a repeated announcement writes nothing


def test_without_an_announcement_the_session_start_detail_names_the_arm_or_nothing(tmp_path):
    lake = Lake(tmp_path / "lake")
    assert last(read_summary(_record(lake, "s3", detail={"arm": "ur5", "test_s": 5})).records("session"))["arm"] == "ur5"
    assert last(read_summary(_record(lake, "s4", detail={"test_s": 5})).records("session"))["arm"] == ""
    # The robot's own announcement wins over the session's word.
    assert last(read_summary(_record(lake, "s5", infos=["jaco"], detail={"arm": "ur5"})).records("session"))["arm"] == "jaco"


def _old_file(lake: Lake, session_id: str, *, joints: int) -> None:
    """A file as the recorder wrote them before issue 18: no ``arm`` in the session record."""
    path = lake.session_path("B", session_id, T0)
    path.parent.mkdir(parents=True, exist_ok=True)
    w = SessionWriter(path, fsync=False)
    w.metadata(MetaRecord("session", {"format": FORMAT, "session_id": session_id, "subject": "B", "experiment": "I",
                                      "site": "lab1", "start_ns": str(T0)}))
    if joints:
        channel = w.channel("/robot/joint_state", messages.JointState, {"key": "neurogaze/lab1/robot/joint_state"})
        for i in range(5):
            w.write(channel, messages.encode(_joint_state(i, joints)), log_time_ns=T0 + i, publish_time_ns=T0 + i,
                    sequence=i)
    w.metadata(MetaRecord("recording", {"end_ns": str(T0 + 10**9), "end_reason": "session end", "messages": "5",
                                        "recovered": "false"}))
    w.finish()


@pytest.fixture
def arms_lake(tmp_path):
    lake = Lake(tmp_path / "lake")
    _record(lake, "new-panda", infos=["panda"], joints=7)
    _record(lake, "new-none", joints=7)  # a robot that announced nothing: not guessed
    _record(lake, "new-so101-detail", detail={"arm": "so101"})
    _old_file(lake, "old-robot", joints=7)
    _old_file(lake, "old-norobot", joints=0)
    return lake


EXPECTED = {"new-panda": "panda", "new-none": None, "new-so101-detail": "so101", "old-robot": "pa10",
            "old-norobot": None}


def test_the_catalog_indexes_the_arm_of_each_file(arms_lake):
    with Catalog(arms_lake.catalog) as catalog:
        catalog.index(arms_lake)
        sessions = dict(catalog.query("SELECT session_id, arm FROM sessions").rows)
        recordings = dict(catalog.query("SELECT session_id, arm FROM recordings").rows)
    assert sessions == EXPECTED and recordings == EXPECTED


def test_migration_0006_gives_rows_indexed_before_it_the_rule_re_indexing_gives(arms_lake):
    assert [m.name for m in migrations()][5] == "sessions_arm"
    with Catalog(arms_lake.catalog) as catalog:
        catalog.index(arms_lake)
    # The catalog as it was at version 5, its rows indexed by code before issue 18.
    con = duckdb.connect(str(arms_lake.catalog))
    con.execute("ALTER TABLE recordings DROP COLUMN arm")
    con.execute("ALTER TABLE sessions DROP COLUMN arm")
    con.execute("DELETE FROM schema_migrations WHERE version = 6")
    con.close()
    with Catalog(arms_lake.catalog) as catalog:  # migrates to 6
        assert catalog.schema_version == 6
        migrated = dict(catalog.query("SELECT session_id, arm FROM sessions").rows)
        catalog.index(arms_lake, rebuild=True)
        rebuilt = dict(catalog.query("SELECT session_id, arm FROM sessions").rows)
    # What the catalog's own rows say: the session's detail ("arm"), else joint states, which before
    # issue 18 were always a PA-10's; a robot's announcement alone is only in the file, read again
    # by the rebuild.
    assert migrated == {"new-panda": "pa10", "new-none": "pa10", "new-so101-detail": "so101", "old-robot": "pa10",
                        "old-norobot": None}
    assert rebuilt == EXPECTED
