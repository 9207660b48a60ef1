"""The paper cell end to end with the worker on the HMI: spoken orders answered by synthesized
"finish" recordings through the real recognizer, and the text console driven in tmux."""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import time
import uuid
import wave

import pytest

from lab.speechgen import some_voices, synthesize
from tests.support.processes import REPO, SHOPFLOOR, endpoint, wait_until

pytestmark = pytest.mark.slow


def worker_steps(rep: dict) -> list[dict]:
    return [e for e in rep["executed"] if "worker" in e["agents"]]


def finishes_checked(journal, channel: str) -> list[dict]:
    """The worker's finishes the daemon journaled, after `shopfloor journal check` has
    verified each against its delivery."""
    check = subprocess.run([*SHOPFLOOR, "journal", "check", str(journal), "--json"], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0 and json.loads(check.stdout)["sound"], check.stdout[-2000:]
    found = []
    for line in journal.read_text().splitlines():
        rec = json.loads(line)
        evidence = rec["data"].get("evidence") or {}
        if rec["kind"] == "status" and evidence.get("kind") == "finished":
            found.append(evidence)
    assert found and all(e["channel"] == channel and e["identity"] == "worker"
                         and e["delay_s"] >= 0 for e in found)
    return found


def test_paper_cell_with_spoken_orders_and_finish_recordings(tmp_path, free_port):
    answers, spoken = tmp_path / "answers", tmp_path / "orders"
    answers.mkdir()
    for i, voice in enumerate(some_voices(8)):  # one recording per order, several voices
        synthesize("finish", voice, answers / f"{i:02d}.wav")
    run = subprocess.run(
        [*SHOPFLOOR, "run", "domains/paper_cell", "--cycles", "1", "--sim-agents",
         "--human", "speech", "--audio-in", str(answers), "--audio-out", str(spoken),
         "--listen", endpoint(free_port()), "--journal", str(tmp_path / "j.journal"), "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.stdout.strip(), run.stderr[-3000:]
    rep = json.loads(run.stdout)
    assert rep["goal_reached"], run.stderr[-3000:]
    steps = worker_steps(rep)
    assert steps and all(e["status"] == "succeeded" for e in steps)
    finishes = finishes_checked(tmp_path / "j.journal", "speech")
    assert len(finishes) == len(steps)
    assert all(e["transcript"] and e["confidence"] in ("verified", "confirmed")
               for e in finishes)
    orders = sorted(spoken.glob("*.wav"))
    assert len(orders) >= len(steps)  # every order spoken (plus the confirmations)
    for path in orders:
        with wave.open(str(path)) as w:
            assert w.getnframes() / w.getframerate() > 0.5


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_paper_cell_with_the_text_console_in_tmux(tmp_path, free_port):
    out = tmp_path / "report.json"
    socket = f"shopfloor-run-{uuid.uuid4().hex[:8]}"
    tmux = ["tmux", "-L", socket]
    cmd = shlex.join([*SHOPFLOOR, "run", "domains/paper_cell", "--sim-agents", "--human",
                      "console", "--listen", endpoint(free_port()), "--journal",
                      str(tmp_path / "j.journal"), "--json", "--quiet"])
    shell = f"cd {shlex.quote(str(REPO))} && {cmd} > {shlex.quote(str(out))}; sleep 30"
    subprocess.run([*tmux, "new-session", "-d", "-x", "200", "-y", "50", shell], check=True)

    def pane() -> str:
        return subprocess.run([*tmux, "capture-pane", "-p", "-J", "-S", "-200"],
                              capture_output=True, text=True).stdout

    try:
        answered = 0
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size):
            shown = pane().count("ORDER ")
            if shown > answered:  # a new order is on screen: the worker answers it
                subprocess.run([*tmux, "send-keys", "finish", "Enter"], check=True)
                answered += 1
            time.sleep(0.2)
        wait_until(lambda: out.exists() and out.read_text().strip().endswith("}"), 30,
                   "the run's report")
    finally:
        screen = pane()
        subprocess.run([*tmux, "kill-server"], capture_output=True)
    rep = json.loads(out.read_text())
    assert rep["goal_reached"], screen[-2000:]
    assert answered == len(worker_steps(rep)) > 0
    assert "Got it, finished." in screen
    assert len(finishes_checked(tmp_path / "j.journal", "console")) == answered
