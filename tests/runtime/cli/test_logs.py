"""Log lines: a timestamp and a level on every line, as text, JSON or for the journal; the
one error line a failing command ends with."""

from __future__ import annotations

import json
import logging
import os
import re

import pytest

from runtime import logs
from runtime.cli import main
from tests.runtime.cli.support import LOG_LINE


@pytest.fixture
def restore_logging():
    """Leave the root logger as the test found it."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    logs.bind(cell=None, run_id=None)


def test_text_lines_carry_timestamp_and_level_on_every_line(capsys, restore_logging):
    logs.setup("text", "info")
    log = logging.getLogger("run")
    log.debug("not shown at info")
    log.info("plan v1 (start): 11 steps")
    try:
        raise ValueError("broken")
    except ValueError:
        log.exception("the planner failed")
    lines = capsys.readouterr().err.splitlines()
    assert all(LOG_LINE.match(line) for line in lines), lines
    assert "not shown" not in "\n".join(lines)
    assert lines[0].endswith("INFO    [run] plan v1 (start): 11 steps")
    assert lines[1].endswith("[run] the planner failed") and " ERROR " in lines[1]
    assert any(line.endswith("ValueError: broken") for line in lines[2:])  # the traceback


def test_json_lines_are_one_object_each_with_context_and_fields(capsys, restore_logging):
    logs.setup("json", "debug")
    logs.bind(cell="paper_cell", run_id="r0123456789")
    logging.getLogger("run").warning("<- r0123456789-v1s2 failed", extra={"action_id":
                                                                           "r0123456789-v1s2"})
    try:
        raise ZeroDivisionError("division by zero")
    except ZeroDivisionError:
        logging.getLogger("runtime.exec.dispatcher").error("oops", exc_info=True)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2
    first, second = (json.loads(line) for line in lines)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", first["ts"])
    assert (first["level"], first["logger"], first["msg"]) == ("warning", "run",
                                                              "<- r0123456789-v1s2 failed")
    assert (first["cell"], first["run_id"], first["action_id"]) == (
        "paper_cell", "r0123456789", "r0123456789-v1s2")
    assert second["level"] == "error" and "ZeroDivisionError" in second["exc"]


def test_journal_lines_carry_the_syslog_priority(tmp_path, monkeypatch, restore_logging):
    """stderr *is* the journal when $JOURNAL_STREAM names its device and inode."""
    with open(tmp_path / "journal", "w+") as stream:
        st = os.fstat(stream.fileno())
        monkeypatch.setattr("sys.stderr", stream)
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        logs.setup("text", "info")
        logging.getLogger("router").info("listening")
        logging.getLogger("router").warning("a\nb")
        stream.seek(0)
        assert stream.read().splitlines() == ["<6>[router] listening", "<4>[router] a",
                                              "<4>[router] b"]
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino + 1}")  # another stream
        assert not logs.is_journal(stream)


def test_a_failing_command_ends_with_one_error_line_in_either_format(capsys, restore_logging):
    assert main(["validate", "no/such/cell"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("shopfloor: error: no/such/cell") and len(err.splitlines()) == 1
    assert main(["validate", "no/such/cell", "--log-format", "json"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    doc = json.loads(line)
    assert (doc["level"], doc["exit_code"]) == ("error", 2) and "no/such/cell" in doc["msg"]


def test_a_bad_log_format_in_the_environment_is_named(capsys, monkeypatch, restore_logging):
    monkeypatch.setenv(logs.FORMAT_ENV, "xml")
    assert main(["validate", "domains/paper_cell"]) == 1
    assert "$SHOPFLOOR_LOG_FORMAT: log format 'xml' is not one of text, json" in \
        capsys.readouterr().err
