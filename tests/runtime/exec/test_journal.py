"""The journal: durable appends, torn-tail tolerance and repair, corruption detection."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.exec import journal
from runtime.exec.journal import Journal, JournalError, replay
from tests.support.processes import REPO, wait_until


def test_records_come_back_in_order_with_increasing_seq(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.jsonl")
    written = [j.append(journal.DISPATCH, {"action_id": f"a{i}"}) for i in range(5)]
    assert [r["seq"] for r in written] == [1, 2, 3, 4, 5]
    assert list(j.records()) == written == replay(tmp_path / "j.jsonl")
    assert all(set(r) == {"seq", "stamp", "kind", "data"} for r in written)
    # A new Journal object (a restarted daemon) continues the sequence.
    assert Journal(tmp_path / "j.jsonl").append(journal.PLAN, {"version": 2})["seq"] == 6


def test_a_missing_journal_is_empty(tmp_path: Path) -> None:
    assert replay(tmp_path / "none.jsonl") == []


def test_unknown_kinds_and_non_json_data_are_refused(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.jsonl")
    with pytest.raises(JournalError, match="kind"):
        j.append("gossip", {})
    with pytest.raises(JournalError, match="JSON"):
        j.append(journal.STATUS, {"obj": object()})
    assert replay(j.path) == []


def test_a_torn_last_line_is_skipped_then_cut_on_append(
    tmp_path: Path, caplog: pytest.LogCaptureFixture,
) -> None:
    path = tmp_path / "j.jsonl"
    Journal(path).append(journal.STATUS, {"state": "running"})
    with open(path, "ab") as fh:
        fh.write(b'{"seq":2,"stamp":1.0,"kind":"status","data":{"sta')
    assert [r["seq"] for r in replay(path)] == [1]
    assert "torn" in caplog.text
    Journal(path).append(journal.STATUS, {"state": "succeeded"})
    records = replay(path)
    assert [(r["seq"], r["data"]["state"]) for r in records] == [(1, "running"),
                                                                 (2, "succeeded")]
    assert path.read_bytes().count(b"\n") == 2, "no record glued to the torn fragment"


def test_corruption_before_the_end_is_an_error_not_silently_dropped(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    for i in range(3):
        j.append(journal.GOAL, {"i": i})
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(lines[0] + b"{broken}\n" + lines[2])
    with pytest.raises(JournalError, match=":2: corrupt"):
        replay(path)
    with pytest.raises(JournalError, match=":2: corrupt"):
        Journal(path).append(journal.GOAL, {"i": 3})
    assert path.read_bytes().count(b"\n") == 3, "a corrupt journal is never truncated"


WRITER = """
import sys
from runtime.exec.journal import Journal, DISPATCH
j = Journal(sys.argv[1])
pad = "x" * 20000
for i in range(1_000_000):
    j.append(DISPATCH, {"i": i, "pad": pad})
    if i == 20:
        print("writing", flush=True)
"""


@pytest.mark.slow
def test_kill_9_mid_stream_then_reopen_append_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        wait_until(lambda: path.stat().st_size > 2_000_000, 20.0, "the writer to write")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    before = replay(path)
    assert len(before) > 20
    assert [r["data"]["i"] for r in before] == list(range(len(before)))
    record = Journal(path).append(journal.REPLAN, {"why": "restart", "at": time.time()})
    after = replay(path)
    assert after[:-1] == before and after[-1] == record
    assert record["seq"] == before[-1]["seq"] + 1
    assert all(json.loads(line) for line in path.read_text().splitlines())
