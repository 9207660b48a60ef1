"""Confirmation instead of silence: real synthesized answers, the real recognizer and the
real TTS. An answer that only sounds like "finish" is asked back about; a verified "yes"
settles it; unclear answers end, after the phrasebook's number of questions, at the
fallback Responder."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from agents.human import FinishGate, ScriptedResponder
from hmi.asr.recognizer import make_recognizer
from hmi.audio import DirectorySink, PcmSource
from hmi.node import SpeechResponder, directory_input
from hmi.phrasing import Phrasebook
from hmi.tts import Pyttsx3Speaker
from lab import speechgen
from runtime.bus.evidence import Delivery, Finish, finish_problem
from runtime.bus.messages import Command
from tests.support.processes import CELL

pytestmark = pytest.mark.slow

SLT = speechgen.Voice("flite", "slt", 1.0)
QUIET = speechgen.Condition()
NOISY = speechgen.Condition(16.0, 50.0, "none", 2)  # machine hum and broadband noise


def answers(tmp_path: Path, *items: speechgen.Item) -> None:
    """One WAV in answers/ holding the worker's utterances in order."""
    parts = [str(item.render(tmp_path / "parts")) for item in items]
    out = tmp_path / "answers" / "1.wav"
    out.parent.mkdir(exist_ok=True)
    subprocess.run(["sox", *parts, str(out)], check=True, capture_output=True)


@pytest.fixture(scope="module")
def recognizer():
    # The decoder's own doubts and questions; what the detector adds is test_detector's.
    return make_recognizer("pocketsphinx", finish_detector=False)


def node(tmp_path: Path, recognizer, fallback=None) -> SpeechResponder:
    speaker = Pyttsx3Speaker(DirectorySink(tmp_path / "headset"), rate=220)
    return SpeechResponder(speaker, recognizer, directory_input(str(tmp_path / "answers")),
                           Phrasebook(), silence_s=3.0, max_prompts=1, fallback=fallback)


def order() -> Command:
    return Command(cell=CELL, action_id="c1", plan_version=1, agent="worker", action="pick",
                   args=["worker"], details={"kind": "ring", "location": "storage_1"})


def test_a_finish_in_machine_noise_is_asked_back_and_confirmed(tmp_path, recognizer):
    """At 16 dB SNR "finish" is never taken on its own (its cohort check is not safe
    there): the HMI asks, and a verified "yes" settles it in the second turn."""
    answers(tmp_path, speechgen.Item("finish", SLT, NOISY), speechgen.Item("yes", SLT, QUIET))
    hmi = node(tmp_path, recognizer)
    assert hmi.order(order()).succeeded
    book = Phrasebook()
    said = [e.text for e in hmi.dialogue if e.speaker == "hmi"]
    assert said[1:] == [book.reply("ask.finish"), book.reply("confirm.finish")]
    first, second = [e for e in hmi.dialogue if e.speaker == "worker"]
    assert (first.command, first.candidate) == (None, "finish") and first.doubt
    assert second.command == "yes"


class AskingSpeaker(Pyttsx3Speaker):
    """The real TTS, and a hook run right after the HMI says `line` (the moment between
    "did you say finish?" and the worker's answer)."""

    def __init__(self, sink: DirectorySink, line: str, hook) -> None:
        super().__init__(sink, rate=220)
        self._line, self._hook = line, hook

    def say(self, text: str) -> Path:
        out = super().say(text)
        if text == self._line:
            self._hook()
        return out


@pytest.mark.parametrize("redeliver", [False, True], ids=["bound", "delivered-anew"])
def test_a_confirmed_finish_is_bound_to_the_order_it_confirms(tmp_path, recognizer,
                                                              redeliver):
    """The order-bound finish rule holds for the confirmation turn too: the yes settles
    the order only as the delivery the daemon was told of (its nonce, channel, time and
    worker); once the order has been delivered anew elsewhere while the question was open
    (the worker screen took it over), the yes to the old question finishes nothing."""
    book = Phrasebook()
    answers(tmp_path, speechgen.Item("finish", SLT, NOISY), speechgen.Item("yes", SLT, QUIET))
    reported: list[Delivery] = []
    gate = FinishGate(order(), report=reported.append)
    speaker = AskingSpeaker(DirectorySink(tmp_path / "headset"), book.reply("ask.finish"),
                            lambda: redeliver and gate.deliver("screen"))
    hmi = SpeechResponder(speaker, recognizer, directory_input(str(tmp_path / "answers")),
                          book, silence_s=3.0, max_prompts=1)
    outcome = hmi.order(order(), gate)
    worker = [e for e in hmi.dialogue if e.speaker == "worker"]
    assert [e.candidate for e in worker] == ["finish", None], worker  # asked, answered
    assert worker[1].command == "yes"
    if redeliver:
        assert not outcome.succeeded and outcome.evidence is None, outcome
        assert "another order" in (outcome.reason or ""), outcome
        assert [d.channel for d in reported] == ["speech", "screen"]
        return
    assert outcome.succeeded, outcome
    finish = Finish.parse(outcome.evidence)
    assert (finish.channel, finish.confidence) == ("speech", "confirmed")
    assert [d.nonce for d in reported] == [finish.nonce]
    assert finish_problem(reported[0], finish, "worker", set()) is None
    assert finish_problem(reported[0], finish, "worker", {finish.nonce}) is not None


def test_finished_is_never_taken_and_unclear_answers_go_to_the_fallback(tmp_path, recognizer):
    """"finished" sounds like finish: it is asked about, never taken. Two unclear answers
    later the order goes to the fallback Responder, which settles it."""
    sentence = "the weather is nice today"
    answers(tmp_path, speechgen.Item("finished", SLT, QUIET),
            speechgen.Item(sentence, SLT, QUIET), speechgen.Item(sentence, SLT, QUIET))
    fallback = ScriptedResponder(0.0)
    hmi = node(tmp_path, recognizer, fallback)
    assert hmi.order(order()).succeeded
    assert fallback.answers == ["finish"]  # settled there, not by the voice
    book = Phrasebook()
    said = [e.text for e in hmi.dialogue if e.speaker == "hmi"]
    assert said[1:] == [book.reply("ask.finish"), book.reply("unclear"), book.reply("fallback")]
    assert all(e.command != "finish" for e in hmi.dialogue if e.speaker == "worker")


def test_no_drops_the_question(tmp_path, recognizer):
    no = speechgen.Item("no", speechgen.Voice("flite", "rms", 1.0), QUIET)
    answers(tmp_path, speechgen.Item("finished", SLT, QUIET), no,
            speechgen.Item("finish", SLT, QUIET))
    hmi = node(tmp_path, recognizer)
    assert hmi.order(order()).succeeded
    said = [e.text for e in hmi.dialogue if e.speaker == "hmi"]
    assert Phrasebook().reply("confirm.no") in said
    assert [e.command for e in hmi.dialogue if e.speaker == "worker"] == [None, "no", "finish"]


def hear(recognizer, item: speechgen.Item, tmp_path: Path, expect: frozenset[str] = frozenset()):
    heard = recognizer.recognize(PcmSource.from_wav(item.render(tmp_path)), 5.0, expect)
    assert heard.latency_ms > 0, f"no speech heard in {item.label}"  # else an empty verdict
    return heard


ASKED = frozenset({"yes", "no", "finish"})  # what the HMI expects after "did you say finish?"


def test_a_no_the_answer_grammar_names_yes_is_no_yes(tmp_path, recognizer):
    """The answer grammar must name something: for this voice (held-out set v4, reported)
    it named "no" "yes" ten times out of twelve. A yes also needs pass 1 to have heard
    exactly a yes, so the worker is asked again instead."""
    demonic = speechgen.Voice("espeak", "en-029+Demonic", 185)
    heard = [hear(recognizer, speechgen.Item("no", demonic, condition), tmp_path, ASKED)
             for condition in (QUIET, NOISY, speechgen.Condition(11.0, 60.0, "click", 7))]
    assert all(h.command != "yes" for h in heard), heard
    yes = hear(recognizer, speechgen.Item("yes", SLT, QUIET), tmp_path, ASKED)
    assert yes.command == "yes", yes


def test_not_yet_is_never_a_yes(tmp_path, recognizer):
    """"not yet" holds two stretches of voice; the answer grammar may still hear "yes" in
    it, so a yes must be one stretch."""
    heard = [hear(recognizer, speechgen.Item("not yet", voice, condition), tmp_path, ASKED)
             for voice in speechgen.TUNING_VOICES[::2] for condition in (QUIET, NOISY)]
    assert all(h.command != "yes" for h in heard), [h for h in heard if h.command == "yes"]
    assert sum(h.command == "no" for h in heard) >= len(heard) // 3  # the rest: asked again


def test_a_finish_pass_one_did_not_place_is_asked_about(tmp_path, recognizer):
    """At 11 dB SNR pass 1 hears this "finish" as "did": a word-length answer it cannot
    place, during an order, is asked about instead of answered with the help text."""
    item = speechgen.Item("finish.", speechgen.Voice("espeak", "en-gb", 200),
                          speechgen.Condition(11.0, 50.0, "click", 3))
    heard = hear(recognizer, item, tmp_path)
    assert heard.command is None and heard.candidate == "finish", heard
    assert heard.doubt.startswith("first pass heard")
