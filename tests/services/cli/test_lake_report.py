"""``neurogaze lake report`` and ``neurogaze lake sql`` on recorded sessions, through the real CLI."""

from __future__ import annotations

import json

import pytest

from services.cli import main
from storage.session_report import report_html
from tests.storage.lake_helpers import report_lake


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return report_lake(tmp_path_factory.mktemp("lake") / "lake")


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_lake_report_and_lake_sql_through_the_cli(recorded, capsys, tmp_path):
    lake, sessions = recorded
    root = str(lake.root)
    assert run(capsys, "lake", "index", "--lake", root)[0] == 0
    code, out, _ = run(capsys, "lake", "sql", "--lake", root, "--format", "json",
                       "SELECT window_index, round(rmse_m * 100, 2) AS rmse_cm FROM window_evaluations "
                       "WHERE session_id = ? AND axis = 'z' ORDER BY window_index", "-p", "t1")
    windows = sessions["t1"].score["window_rmse_cm"]
    assert code == 0 and json.loads(out) == [{"window_index": k, "rmse_cm": round(w["rmse_cm"]["z"], 2)}
                                             for k, w in enumerate(windows)]
    target = report_html(sessions["t2"].path)
    assert not target.exists()
    code, out, _ = run(capsys, "lake", "report", "--lake", root, "t2")
    assert code == 0 and out.strip() == str(target) and target.is_file()
    code, out, _ = run(capsys, "lake", "report", "--lake", root, "t1", "--out", str(tmp_path / "elsewhere"), "--json")
    assert code == 0 and json.loads(out) == {"session": "t1", "reports": [str(tmp_path / "elsewhere" / "report.html")]}
    assert "<h1>Session t1</h1>" in (tmp_path / "elsewhere" / "report.html").read_text()
    code, out, _ = run(capsys, "lake", "report", str(sessions["t3"].path), "--out", str(tmp_path / "by-file"))
    assert code == 0 and (tmp_path / "by-file" / "positions.png").is_file()
    cases = [
        (["lake", "report", "--lake", root, "nope"], "no session 'nope' in the catalog"),
        (["lake", "report", "--lake", root, "c1"], "session c1 has no test phase"),
        (["lake", "report", str(tmp_path / "missing.mcap")], "no such session file"),
    ]
    for argv, expected in cases:
        code, out, err = run(capsys, *argv)
        assert code == 2, (argv, out, err)
        assert expected in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
