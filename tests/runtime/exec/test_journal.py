"""The journal: durable appends, torn-tail tolerance and repair, corruption detection."""

from __future__ import annotations

import errno
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.cli import main
from runtime.exec import journal
from runtime.exec.journal import Journal, JournalError, replay
from tests.support.processes import REPO, wait_until


def test_records_come_back_in_order_with_increasing_seq(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.jsonl")
    written = [j.append(journal.DISPATCH, {"action_id": f"a{i}"}) for i in range(5)]
    assert [r["seq"] for r in written] == [1, 2, 3, 4, 5]
    assert list(j.records()) == written == replay(tmp_path / "j.jsonl")
    assert all(set(r) == {"seq", "stamp", "kind", "data", "crc"} for r in written)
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
    with pytest.raises(JournalError, match=":2: corrupt record: not JSON"):
        replay(path)
    with pytest.raises(JournalError, match=":2: corrupt record: not JSON"):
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


def three_records(path: Path) -> list[bytes]:
    j = Journal(path)
    for i in range(3):
        j.append(journal.GOAL, {"i": i})
    j.close()
    return path.read_bytes().splitlines(keepends=True)


def test_an_altered_record_is_named_by_its_checksum(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    lines = three_records(path)
    path.write_bytes(lines[0] + lines[1].replace(b'"i":1', b'"i":7') + lines[2])
    (problem,) = journal.scan(path).problems
    assert (problem.line, problem.what) == (2, "checksum mismatch: the record was altered "
                                               "or damaged")
    with pytest.raises(JournalError, match=r"j\.jsonl:2: checksum mismatch"):
        replay(path)


def test_a_missing_record_is_a_gap(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    lines = three_records(path)
    path.write_bytes(lines[0] + lines[2])
    (problem,) = journal.scan(path).problems
    assert problem.describe(path) == f"{path}:2: seq 3: gap: seq 3 follows seq 1 " \
        "(1 record(s) missing)"
    with pytest.raises(JournalError, match="gap"):
        Journal(path).append(journal.GOAL, {"i": 3})
    assert path.read_bytes() == lines[0] + lines[2], "an unsound journal is never written to"


def test_records_of_an_older_shopfloor_without_checksums_are_not_trusted(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    path.write_text('{"seq":1,"stamp":1.0,"kind":"goal","data":{}}\n')
    (problem,) = journal.scan(path).problems
    assert "without a checksum" in problem.what


def test_a_journal_is_unfinished_until_its_end_record(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.jsonl")
    assert not journal.unfinished([])
    j.append(journal.START, {"run_id": "r0123456789"})
    j.append(journal.PLAN, {})
    assert journal.unfinished(list(j.records()))
    j.append(journal.END, {"reason": "goal reached"})
    assert not journal.unfinished(list(j.records()))


def test_a_full_disk_holds_records_in_order_and_writes_them_once_there_is_room(disks):
    disk = disks.mount("64k")
    path = disk / "j.jsonl"
    j = Journal(path)
    j.append(journal.START, {"run_id": "r0123456789"})
    filler = disks.fill(disk)
    written = [j.append(journal.STATUS, {"i": i, "pad": "p" * 500}, sync=False)
               for i in range(20)]
    assert j.fault is not None and j.fault.errno == errno.ENOSPC
    assert not j.sync() and not j.retry()
    on_disk = journal.scan(path)
    assert on_disk.problems == [] and on_disk.torn_bytes == 0, "no half record on disk"
    assert [r["seq"] for r in on_disk.records] == list(range(1, len(on_disk.records) + 1))
    filler.unlink()
    assert j.retry() and j.fault is None
    j.append(journal.END, {"reason": "goal reached"})
    j.close()
    assert [r["seq"] for r in replay(path)] == list(range(1, 23))
    assert replay(path)[1:21] == written


def test_journal_check_says_what_is_wrong_and_exits_non_zero(tmp_path: Path, capsys) -> None:
    path = tmp_path / "j.jsonl"
    lines = three_records(path)
    assert main(["journal", "check", str(path)]) == 5  # records, but no run
    path.write_bytes(lines[0] + lines[2] + b'{"seq":4,')
    assert main(["journal", "check", str(path), "--json"]) == 5
    out = capsys.readouterr().out
    verdict = json.loads(out[out.index("{\n"):])
    assert verdict["sound"] is False and verdict["torn_tail_bytes"] == 9
    assert verdict["problems"][0] == f"{path}:2: seq 3: gap: seq 3 follows seq 1 " \
        "(1 record(s) missing)"
    assert main(["journal", "check", str(tmp_path / "none")]) == 1
