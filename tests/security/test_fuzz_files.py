"""Fuzz of every file reader: BDF/EDF, the tracker CSV, MCAP session files, model files.

Each reader, given a hostile file (a real one cut short, overwritten, spliced, or noise: see
``mutate``), returns what it read or raises its documented error, within the per-example deadline,
and never crashes the process:

=========================================  =========================================
reader                                      documented error
=========================================  =========================================
``shared.io.edf.read_signals``              ``SignalFileError``
``shared.io.recording.load_signals``        ``RecordingError``
``shared.io.positions.read_positions``      ``PositionFileError``
``shared.io.recording.load_positions``      ``RecordingError``
``shared.model_file.loads_model``           ``ModelFileError``
``storage.mcap_reader.read_summary``,       ``ReadError`` (a ``LakeError``)
``iter_messages``, ``verify_file``
``storage.facts.read_facts``                ``ReadError``, ``ValueError`` (its facts)
``storage.recover.recover_file``            ``LakeError``
``storage.replay.McapStreamSource``         ``SourceError``
=========================================  =========================================

The BDF/EDF readers run in a child process (tests/security/fuzz_signals.py): they sit on C code.
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.acquisition.block import SourceError
from shared.io.positions import PositionFileError, read_positions, write_positions
from shared.io.edf import SignalFileError, read_signals
from shared.io.recording import RecordingError, load_positions, load_signals
from shared.model_file import ModelFileError, dumps_model, loads_model
from storage.lake import Lake, LakeError
from tests.security.mutate import FUZZ, examples, mutated, text_mutated

ROOT = Path(__file__).resolve().parents[2]


def test_bdf_and_edf_readers_survive_hostile_files(tmp_path):
    n = examples(400)
    r = subprocess.run([sys.executable, "-m", "tests.security.fuzz_signals", str(tmp_path), str(n)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300 * max(1, n // 400))
    last = tmp_path / "last-input.bin"
    if r.returncode < 0:
        pytest.fail(f"the BDF/EDF reader crashed the process (signal {-r.returncode}) on the input kept in {last}")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert f"{n} inputs read or refused" in r.stdout


#: tests/security/corpus/signals: every header that ever got past the readers, and what it must say.
SIGNAL_CORPUS = {
    "zero-record-duration.bdf": "a data record lasts 0 s",
    "negative-record-duration.edf": "a data record lasts -1 s",
    "non-numeric-duration.bdf": "'duration of a data record' is 'one', not a number",
    "zero-samples-per-record.bdf": "signal 1 has 0 samples per record",
    "negative-samples-per-record.edf": "signal 2 has -5 samples per record",
    "signal-count-mismatch.bdf": "does not match its 6 signals",
    "header-size-mismatch.edf": "header size 512 bytes does not match its 4 signals",
    "truncated-signal-headers.bdf": "signal headers are cut short",
}


def test_signal_corpus_is_refused_in_one_line(tmp_path):
    from shared.model_file import save_model
    from tests.storage.lake_helpers import fitted_model

    corpus = ROOT / "tests" / "security" / "corpus" / "signals"
    assert sorted(p.name for p in corpus.iterdir()) == sorted(SIGNAL_CORPUS)
    for name, message in SIGNAL_CORPUS.items():
        with pytest.raises(SignalFileError, match=re.escape(message)) as caught:
            read_signals(corpus / name)
        assert "\n" not in str(caught.value) and name in str(caught.value)
        with pytest.raises(RecordingError, match=re.escape(message)):
            load_signals(corpus / name)
    # And on the command line: one line on stderr, no traceback.
    save_model(fitted_model(), tmp_path / "model.json")
    r = subprocess.run([sys.executable, "-m", "services.cli", "evaluate", "--model", str(tmp_path / "model.json"),
                        "--eeg", str(corpus / "zero-record-duration.bdf"), "--positions", str(tmp_path / "none.csv")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "a data record lasts 0 s" in r.stderr, r.stderr


@pytest.fixture(scope="module")
def csv_seed(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("csv") / "positions.csv"
    t = np.arange(20) / 500.0
    write_positions(path, t, np.column_stack([np.sin(t), np.cos(t), t]))
    return path.read_text()


def test_tracker_csv_readers_survive_hostile_files(csv_seed, tmp_path):
    path = tmp_path / "positions.csv"

    @settings(FUZZ, max_examples=examples(400))
    @given(text=text_mutated(csv_seed))
    def run(text: str) -> None:
        path.write_text(text, encoding="latin-1")
        try:
            track = read_positions(path)
            assert np.all(np.isfinite(track.xyz)) and track.xyz.shape[1] == 3
        except PositionFileError as exc:
            assert str(exc)
        try:
            load_positions(path)
        except RecordingError as exc:
            assert str(exc)

    run()


@pytest.fixture(scope="module")
def model_seed() -> str:
    from tests.storage.lake_helpers import fitted_model

    return dumps_model(fitted_model())


def test_model_files_survive_hostile_text(model_seed):
    loads_model(model_seed)  # the seed itself is a valid model

    @settings(FUZZ, max_examples=examples(300))
    @given(text=st.one_of(text_mutated(model_seed), mutated(model_seed.encode(), header=2048).map(
        lambda b: b.decode("latin-1"))))
    def run(text: str) -> None:
        for form in (text, text.encode("latin-1")):
            try:
                loads_model(form)
            except ModelFileError as exc:
                assert str(exc)

    run()


@pytest.fixture(scope="module")
def session_file(tmp_path_factory) -> bytes:
    from tests.storage.lake_helpers import fitted_model, model_announcement, record_evaluated_session

    lake = Lake(tmp_path_factory.mktemp("lake"))
    model = model_announcement("v1", "B", 1_735_689_600 * 10**9, "s0")
    assert fitted_model() is not None
    path = record_evaluated_session(lake, "fuzzed", "B", "I", 1_735_689_600 * 10**9, model, 0.8, 2.0, samples=40)
    return path.read_bytes()


def _replay(path: Path) -> None:
    import storage.replay  # noqa: F401  (registers .mcap with open_replay)
    from shared.acquisition.replay import open_replay

    src = open_replay(path, kind="eeg", speed=None)
    try:
        src.open()
        while src.read(timeout=1.0) is not None:
            pass
    finally:
        src.close()


def _recover(path: Path) -> None:
    from storage.recover import recover_file

    out = path.with_name("recovered.mcap")
    out.unlink(missing_ok=True)
    recover_file(path, out)


def _readers() -> dict[str, tuple]:
    from storage.facts import read_facts
    from storage.mcap_reader import iter_messages, read_summary, verify_file

    return {
        "read_summary": (read_summary, (LakeError,)),
        "iter_messages": (lambda p: sum(1 for _ in iter_messages(p)), (LakeError,)),
        "verify_file": (verify_file, (LakeError,)),
        "read_facts": (lambda p: read_facts(p, "input.mcap"), (LakeError, ValueError)),
        "recover_file": (_recover, (LakeError,)),
        "replay": (_replay, (SourceError,)),
    }


# Escapes this fuzz once found in storage/ (a record length of 2**62 as MemoryError, a damaged zstd
# frame under CRC 0 as ZstdError, a non-numeric start_ns as ValueError from recover) are fixed; their
# reproducers are below.  Nothing may escape now but the documented errors.


@pytest.mark.parametrize("reader", list(_readers()))
def test_session_file_readers_survive_hostile_files(session_file, tmp_path, reader):
    read, documented = _readers()[reader]

    @settings(FUZZ, max_examples=examples(150))
    @given(blob=mutated(session_file, header=1024, max_noise=4096))
    def run(blob: bytes) -> None:
        path = tmp_path / "input.mcap"
        path.write_bytes(blob)
        try:
            read(path)
        except documented as exc:
            assert str(exc)

    run()


def _records(blob: bytes):
    """(opcode, offset, length) of the top-level MCAP records (the spec: 8-byte magic, then records
    of a 1-byte opcode and an 8-byte little-endian length)."""
    off = 8
    while off + 9 <= len(blob):
        (n,) = struct.unpack_from("<Q", blob, off + 1)
        yield blob[off], off, n
        off += 9 + n


def _first_chunk(blob: bytes) -> tuple[int, int]:
    """Offsets of the first chunk's uncompressed-CRC field and of its records' length field."""
    off = next(o for op, o, _ in _records(blob) if op == 0x06) + 9
    (comp_len,) = struct.unpack_from("<I", blob, off + 28)
    return off + 24, off + 32 + comp_len


def _huge_record_length(seed: bytes) -> bytes:
    out = bytearray(seed)
    _, data = _first_chunk(seed)
    struct.pack_into("<Q", out, data, 2**62)
    return bytes(out)


def _bad_zstd_frame(seed: bytes) -> bytes:
    out = bytearray(seed)
    crc, data = _first_chunk(seed)
    struct.pack_into("<I", out, crc, 0)  # CRC 0: "not computed" in the spec, so decompression comes first
    out[data + 8:data + 12] = b"\0\0\0\0"  # no zstd magic
    return bytes(out)


def _bad_start_time(seed: bytes) -> bytes:
    out = bytearray(seed)
    at = 0
    while (at := out.find(b"start_ns", at)) >= 0:
        (size,) = struct.unpack_from("<I", out, at + 8)
        if 0 < size < 30:
            out[at + 13:at + 14] = b"x"  # a digit of the value
        at += 8
    data_end = next(o for op, o, _ in _records(seed) if op == 0x0F)
    return bytes(out[:data_end])  # unfinished, as a crash leaves it


@pytest.mark.parametrize("case", [
    ("verify_file", _huge_record_length),
    ("iter_messages", _huge_record_length),
    ("iter_messages", _bad_zstd_frame),
    ("recover_file", _bad_start_time),
], ids=["huge-length-verify", "huge-length-iter", "zstd-frame", "recover-start-ns"])
def test_once_escaping_damage_is_refused_with_the_documented_error(session_file, tmp_path, case):
    reader, damage = case
    read, documented = _readers()[reader]
    path = tmp_path / ("input.mcap.part" if damage is _bad_start_time else "input.mcap")
    path.write_bytes(damage(session_file))
    if damage is _bad_start_time:
        # Recovery keeps what is readable: an unreadable start time is recorded as unknown (0).
        read(path)
        from storage.mcap_reader import read_summary

        assert read_summary(tmp_path / "recovered.mcap").messages > 0
        return
    with pytest.raises(documented):
        read(path)
