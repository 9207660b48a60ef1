"""The speech HMI node end to end: a bus command becomes a spoken order (real pyttsx3), the
worker's recorded answer is recognized (real pocketsphinx) and comes back as a status."""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import pytest

from agents.human import PROBLEM_REASON, HumanProxy
from hmi.asr.recognizer import make_recognizer
from hmi.audio import DirectorySink
from hmi.node import SpeechResponder, directory_input
from hmi.phrasing import Phrasebook, order_request
from hmi.responders import build_responder
from hmi.tts import Pyttsx3Speaker
from lab import speechgen
from runtime.bus.messages import Command
from tests.support.processes import CELL, Monitor

VOICE = speechgen.Voice("flite", "slt", 1.0)


def command(action_id: str, action: str = "pick", **details) -> Command:
    details = details or {"part": "base_1", "kind": "finished_part", "location": "workspace"}
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent="human1",
                   action=action, args=["human1"], details=details)


def answer(directory: Path, name: str, *words: str, gap: float = 0.0) -> Path:
    """One WAV holding the worker's utterances in order (optionally after `gap` s of noise)."""
    parts = []
    if gap:
        parts.append(speechgen.silence(directory / f"{name}-gap.wav", gap))
    for i, word in enumerate(words):
        parts.append(speechgen.synthesize(word, VOICE, directory / f"{name}-{i}.wav"))
    out = directory / "answers" / f"{name}.wav"
    out.parent.mkdir(exist_ok=True)
    subprocess.run(["sox", *map(str, parts), str(out)], check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def recognizer():
    return make_recognizer("pocketsphinx")


def responder(tmp_path: Path, recognizer, silence_s: float = 5.0) -> SpeechResponder:
    speaker = Pyttsx3Speaker(DirectorySink(tmp_path / "headset"), rate=220)
    return SpeechResponder(speaker, recognizer, directory_input(str(tmp_path / "answers")),
                           Phrasebook(), silence_s=silence_s, max_prompts=2)


def test_order_request_speaks_kinds_and_partners() -> None:
    cmd = Command(cell=CELL, action_id="c1", plan_version=1, agent="worker",
                  action="cooperate", role="partner", agents=["worker", "robot2"],
                  details={"part": "ring_1", "kind": "ring", "host": "base_1",
                           "location": "workspace", "waypoints": [[0.1, 0.2, 0.3]]})
    text = Phrasebook().order(order_request(cmd))
    assert text == "Worker, please guide robot two to place the ring on base one at the workspace."


@pytest.mark.slow
def test_spoken_dialogue_through_the_bus(tmp_path, recognizer, bus_pair) -> None:
    answer(tmp_path, "1", "finish")
    answer(tmp_path, "2", "repeat", "finish")
    answer(tmp_path, "3", "problem")
    node = responder(tmp_path, recognizer)
    daemon, agent_bus = bus_pair
    monitor = Monitor(daemon, "human1")
    with HumanProxy(agent_bus, "human1", node, heartbeat_period=0.1):
        for i in (1, 2, 3, 4):
            monitor.send(command(f"h{i}"))
        assert monitor.wait_final("h1", 60).state == "succeeded"
        assert monitor.wait_final("h2", 60).state == "succeeded"
        third = monitor.wait_final("h3", 60)
        assert (third.state, third.reason) == ("failed", PROBLEM_REASON)
        fourth = monitor.wait_final("h4", 60)  # the directory is used up
        assert fourth.state == "failed" and "no audio input" in fourth.reason
    said = [e.text for e in node.dialogue if e.speaker == "hmi"]
    order = "Worker, please pick the finished part at the workspace."
    assert said == [order, "Got it, finished.",
                    order, order, "Got it, finished.",  # "repeat" says the order again
                    order, Phrasebook().reply("confirm.problem"),
                    order]
    heard = [e.command for e in node.dialogue if e.speaker == "worker"]
    assert heard == ["finish", "repeat", "finish", "problem"]
    assert len(list((tmp_path / "headset").glob("*.wav"))) == len(said)


@pytest.mark.slow
def test_silence_reprompts_then_gives_up(tmp_path, recognizer) -> None:
    answer(tmp_path, "1", "finish", gap=1.5)  # worker answers after one re-prompt
    speechgen.silence(tmp_path / "answers" / "2.wav", 3.5)  # worker never answers
    node = responder(tmp_path, recognizer, silence_s=1.5)
    assert node.order(command("s1")).succeeded
    reprompt = Phrasebook().reply("reprompt")
    assert [e.text for e in node.dialogue].count(reprompt) == 1
    outcome = node.order(command("s2"))
    assert not outcome.succeeded and "no answer" in outcome.reason


@pytest.mark.slow
def test_unknown_speech_gets_help_not_a_command(tmp_path, recognizer) -> None:
    answer(tmp_path, "1", "the weather is nice today", "finish")
    node = responder(tmp_path, recognizer)
    assert node.order(command("u1")).succeeded
    assert Phrasebook().reply("help") in [e.text for e in node.dialogue]
    assert [e.command for e in node.dialogue if e.speaker == "worker"] == [None, "finish"]


def test_no_input_device_falls_back_to_console_once(capsys) -> None:
    from hmi.audio import find_input_device
    from hmi.console import ConsoleResponder

    if find_input_device() is not None:
        pytest.skip("this machine has an audio input device")
    chosen = build_responder(Phrasebook())
    assert isinstance(chosen, ConsoleResponder)
    err = capsys.readouterr().err
    assert err.count("no audio input device found") == 1 and "Traceback" not in err


def test_audio_in_directory_selects_speech(tmp_path) -> None:
    (tmp_path / "answers").mkdir()
    chosen = build_responder(Phrasebook(), audio_in=str(tmp_path / "answers"),
                             audio_out=str(tmp_path / "headset"), silence_s=2.0)
    assert isinstance(chosen, SpeechResponder) and chosen.silence_s == 2.0
    assert chosen.next_audio() is None  # an empty directory has no answers


@pytest.mark.slow
def test_an_order_whose_time_runs_out_is_said_to_have_timed_out(tmp_path, recognizer) -> None:
    """The order's time (wall clock, as the daemon counts it) runs out before the worker
    answered: the HMI says it timed out and what happens next, and the order fails as not
    answered in time. (WAV audio is read faster than real time, so the order's time is
    made shorter than speaking it takes.)"""
    answer(tmp_path, "1", "finish")
    node = responder(tmp_path, recognizer)
    outcome = node.order(dataclasses.replace(command("t1"), timeout=0.05))
    assert (outcome.succeeded, outcome.reason) == (False, "the worker did not answer in time (0 s)")
    said = [e.text for e in node.dialogue if e.speaker == "hmi"]
    assert said[-1] == Phrasebook().reply("timed_out")
    assert Phrasebook().reply("confirm.finish") not in said
