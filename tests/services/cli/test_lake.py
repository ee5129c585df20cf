"""The lake's layout and root resolution, and ``neurogaze lake ...`` run in-process through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import main
from storage.lake import LAKE_ENV, Lake, LakeError, check_name, resolve_root
from tests.storage.lake_helpers import MONTH_NS, model_announcement, record_evaluated_session

T0 = 1_735_689_600 * 10**9


def test_lake_root_precedence_flag_env_config_default(tmp_path):
    env = {LAKE_ENV: str(tmp_path / "env"), "XDG_DATA_HOME": str(tmp_path / "xdg")}
    assert resolve_root(tmp_path / "flag", "cfg", env) == tmp_path / "flag"
    assert resolve_root(None, str(tmp_path / "cfg"), env) == tmp_path / "env"
    assert resolve_root(None, str(tmp_path / "cfg"), {"XDG_DATA_HOME": env["XDG_DATA_HOME"]}) == tmp_path / "cfg"
    assert resolve_root(None, "", {"XDG_DATA_HOME": env["XDG_DATA_HOME"]}) == tmp_path / "xdg" / "neurogaze" / "lake"


def test_layout_is_subject_date_session_and_never_reuses_a_name(tmp_path):
    lake = Lake(tmp_path)
    first = lake.session_path("B", "s1", T0)
    assert first.relative_to(tmp_path).as_posix() == "B/2025-01-01/s1.mcap"
    first.parent.mkdir(parents=True)
    first.write_bytes(b"")
    assert lake.session_path("B", "s1", T0).name == "s1~2.mcap"
    (first.parent / "s1~2.mcap.part").write_bytes(b"")
    assert lake.session_path("B", "s1", T0, partial=True).name == "s1~3.mcap.part"
    assert lake.session_path("../etc", "a/b", T0).relative_to(tmp_path).parts[:1] == ("etc",)
    with pytest.raises(LakeError, match="must be 1-128 letters"):
        check_name("a/b", "session id")


@pytest.fixture
def lake_dir(tmp_path):
    lake = Lake(tmp_path / "lake")
    model = model_announcement("mv1", "B", T0, "train-B")
    for k in range(2):
        record_evaluated_session(lake, f"s{k}", "B", "I", T0 + (k + 1) * MONTH_NS, model, 0.8, 3.0)
    return lake.root


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_index_ls_sql_through_the_cli(lake_dir, capsys, monkeypatch):
    monkeypatch.setenv(LAKE_ENV, str(lake_dir))  # the environment names the lake for every command
    code, out, _ = run(capsys, "lake", "index", "--json")
    assert code == 0 and json.loads(out)["indexed"] == 2
    code, out, _ = run(capsys, "lake", "ls", "--subject", "B", "--format", "json")
    assert code == 0 and [r["session_id"] for r in json.loads(out)] == ["s0", "s1"]
    code, out, _ = run(capsys, "lake", "sql", "SELECT session_id FROM sessions WHERE subject = ? ORDER BY 1",
                       "-p", "B", "--format", "csv")
    assert code == 0 and out == "session_id\ns0\ns1\n"
    code, out, _ = run(capsys, "lake", "sql", "--named", "drift_trend")
    assert code == 0 and "cc_per_month" in out and "(3 rows)" in out
    code, out, _ = run(capsys, "lake", "sql", "--list")
    assert code == 0 and "subject_cc_since" in out


def test_cli_errors_are_one_line(lake_dir, tmp_path, capsys):
    run(capsys, "lake", "index", "--lake", str(lake_dir))
    cases = [
        (["lake", "sql", "--lake", str(lake_dir), "DELETE FROM sessions"], "read-only here: expected a SELECT statement, got DELETE"),
        (["lake", "sql", "--lake", str(lake_dir), "SELECT 1", "-p", "1", "-P", "a=1"], "either by position"),
        (["lake", "sql", "--lake", str(lake_dir), "--named", "subject_cc_since"], "needs -P subject=..."),
        (["lake", "sql", "--lake", str(lake_dir), "--named", "nope"], "no named query 'nope'"),
        (["lake", "sql", "--lake", str(tmp_path / "empty"), "--via", "local", "SELECT 1"], "no catalog at"),
        (["lake", "export", "--lake", str(lake_dir), "zz", "--format", "csv", "--out", str(tmp_path)], "no finished file of session 'zz'"),
        (["lake", "index", "--lake", str(lake_dir), str(tmp_path / "missing.mcap")], "no such file to index"),
        (["lake", "check", str(tmp_path / "missing.mcap")], "no such session file"),
        (["lake", "recover", str(tmp_path / "missing.mcap.part")], "no such file to recover"),
    ]
    for argv, expected in cases:
        code, out, err = run(capsys, *argv)
        assert code == 2, (argv, out, err)
        assert expected in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)


def test_recover_then_index_through_the_cli(lake_dir, capsys):
    [one] = [p for p in Path(lake_dir).rglob("s0.mcap")]
    part = one.with_name("s9.mcap.part")
    part.write_bytes(one.read_bytes()[: one.stat().st_size - 400])
    code, out, _ = run(capsys, "lake", "recover", "--lake", str(lake_dir), "--json")
    [report] = json.loads(out)
    assert code == 0 and report["output"].endswith("s9.mcap") and report["messages"] > 0
    code, out, _ = run(capsys, "lake", "recover", "--lake", str(lake_dir))
    assert code == 0 and "already recovered" in out
    code, out, _ = run(capsys, "lake", "check", report["output"])
    assert code == 0 and json.loads(out)["messages"] == report["messages"]
    code, out, err = run(capsys, "lake", "index", "--lake", str(lake_dir))
    # The recovered copy carries s0's session id: two recordings of one session.
    assert code == 0 and "indexed 3 file(s)" in out and "unfinished" in err
    code, out, _ = run(capsys, "lake", "sql", "--lake", str(lake_dir), "--format", "json",
                       "SELECT recordings, recovered FROM sessions WHERE session_id = 's0'")
    assert json.loads(out) == [{"recordings": 2, "recovered": True}]
