"""Key expressions: the table, the builders, and how Zenoh matches them."""

from __future__ import annotations

import subprocess
import sys

import pytest
import zenoh

from shared import keys, messages


def test_every_stream_key_is_valid_and_names_a_message_type():
    for row in keys.STREAMS:
        key = keys.key("lab1", row.stream)
        assert str(zenoh.KeyExpr(key)) == key
        assert key.startswith("neurogaze/lab1/")
        assert messages.message_type(row.message)  # raises for a misspelt type


def test_builders():
    assert keys.eeg_raw("lab1") == "neurogaze/lab1/eeg/raw"
    assert keys.robot_command("b") == "neurogaze/b/robot/command"
    assert keys.stream_info("lab1", "tracker") == "neurogaze/lab1/tracker/info"
    assert keys.service_health("lab1", "decoder") == "neurogaze/lab1/@svc/decoder/health"
    assert keys.service_alive("lab1", "decoder") == "neurogaze/lab1/@svc/decoder/alive"


def test_service_keys_stay_out_of_stream_wildcards():
    everything = zenoh.KeyExpr(keys.all_streams("lab1"))
    assert everything.intersects(zenoh.KeyExpr(keys.features("lab1")))
    assert not everything.intersects(zenoh.KeyExpr(keys.service_health("lab1", "decoder")))
    alive = zenoh.KeyExpr(keys.all_services_alive("lab1"))
    assert alive.intersects(zenoh.KeyExpr(keys.service_alive("lab1", "decoder")))
    assert not alive.intersects(zenoh.KeyExpr(keys.service_alive("lab2", "decoder")))


@pytest.mark.parametrize("bad", ["", "a/b", "**", "@x", "lab 1", "*"])
def test_bad_site_names(bad):
    with pytest.raises(keys.KeyExprError, match="site must be one key chunk"):
        keys.eeg_raw(bad)


def test_unknown_stream():
    with pytest.raises(keys.KeyExprError, match="unknown stream 'eeg/filtered'; expected one of"):
        keys.key("lab1", "eeg/filtered")


def test_markdown_table_from_the_command_line():
    out = subprocess.run([sys.executable, "-m", "shared.keys", "--site", "lab1"], check=True,
                         capture_output=True, text=True).stdout
    lines = out.strip().splitlines()
    assert lines[0].startswith("| key |") and len(lines) == 2 + len(keys.STREAMS) + len(keys.SERVICE_KEYS)
    assert "| `neurogaze/lab1/eeg/raw` | EegBlock |" in out
    assert "`neurogaze/lab1/@svc/<service>/health` | Health" in out


def test_the_catalog_and_trainer_keys_are_service_keys():
    assert keys.catalog_sql("lab1") == "neurogaze/lab1/@svc/catalog/sql"
    assert keys.catalog_index("lab1") == "neurogaze/lab1/@svc/catalog/index"
    assert keys.catalog_registry("lab1") == "neurogaze/lab1/@svc/catalog/registry"
    assert keys.job_updates("lab1") == "neurogaze/lab1/@svc/catalog/jobs/*"
    assert keys.job_updates("lab1", "0123abcd") == "neurogaze/lab1/@svc/catalog/jobs/0123abcd"
    assert keys.trainer_job("lab1", "trainer-a") == "neurogaze/lab1/@svc/trainer-a/job"
    everything = zenoh.KeyExpr(keys.all_streams("lab1"))
    for k in (keys.catalog_sql("lab1"), keys.job_updates("lab1", "x1"), keys.trainer_job("lab1", "trainer")):
        assert not everything.intersects(zenoh.KeyExpr(k))  # the recorder's subscription never sees them
    with pytest.raises(keys.KeyExprError):
        keys.job_updates("lab1", "a/b")


def test_trainer_names():
    assert keys.is_trainer("trainer") and keys.is_trainer("trainer-a") and keys.is_trainer("trainer-lab.host-12")
    assert not keys.is_trainer("trainers") and not keys.is_trainer("catalog") and not keys.is_trainer("decoder-trainer")
