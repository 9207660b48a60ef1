"""Speech in: real pocketsphinx on synthesized utterances (flite and espeak-ng voices at
several speeds); vosk against a real model when one is configured."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from hmi.asr import VOSK_MODEL_ENV, command_for
from hmi.asr.recognizer import Recognizer, make_recognizer
from hmi.audio import PcmSource
from lab import speechgen
from runtime.errors import ShopfloorError
from tests.support.processes import SHOPFLOOR


@pytest.mark.parametrize(
    ("text", "command"),
    [("finish", "finish"), ("FINISH", "finish"), ("repeat", "repeat"), ("problem", "problem"),
     ("i cannot", "problem"), ("cannot", "problem"), ("help", "help"), ("finished", None),
     ("finish it", None), ("fish", None), ("", None), ("i finish the box", None)],
)
def test_only_whole_command_phrases_count(text: str, command: str | None) -> None:
    assert command_for(text) == command


@pytest.fixture(scope="module")
def sphinx() -> Recognizer:
    return make_recognizer("pocketsphinx")


@pytest.fixture(scope="module")
def audio(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("speech")


def recognize(recognizer: Recognizer, path: Path):
    return recognizer.recognize(PcmSource.from_wav(path))


@pytest.mark.slow
def test_finish_is_detected_across_voices_and_speeds(sphinx, audio) -> None:
    items = speechgen.corpus(["finish"], speechgen.all_voices(), audio)
    heard = [recognize(sphinx, path) for _, _, path in items]
    hits = [h for h in heard if h.command == "finish"]
    missed = [(v.label, h.text) for (_, v, _), h in zip(items, heard, strict=True)
              if h.command != "finish"]
    assert len(hits) >= 0.9 * len(items), f"missed: {missed}"
    assert all(h.latency_ms > 0 for h in hits)


def finish_false_accepts(recognizer: Recognizer, words: list[str], voices, audio: Path):
    """(word, voice, text) of every distractor utterance that came out as "finish"."""
    wrong = []
    for word, voice, path in speechgen.corpus(words, voices, audio):
        heard = recognize(recognizer, path)
        if heard.command == "finish":
            wrong.append((word, voice.label, heard.text))
    return wrong


@pytest.mark.slow
def test_distractors_and_silence_are_never_finish(sphinx, audio) -> None:
    """Every distractor with every voice, near homophones ("finished?", "furnish",
    "spanish", "fish") included: the acceptance criterion is none taken for "finish"."""
    wrong = finish_false_accepts(sphinx, list(speechgen.DISTRACTORS), speechgen.all_voices(),
                                 audio)
    assert not wrong, f"taken for finish: {wrong}"
    assert recognize(sphinx, speechgen.silence(audio / "silence.wav", 3.0)).command is None


def test_a_verdict_does_not_depend_on_what_was_heard_before(sphinx, audio) -> None:
    """Decoder and VAD state are reset per source, so a recording gets one verdict in any
    order (pocketsphinx's adapting noise estimate once flipped "fish" to "finish")."""
    items = speechgen.corpus(["fish", "finish", "finished?", "spanish"],
                             speechgen.some_voices(3), audio)

    def verdicts(order):
        return {path: (h.command, h.text)
                for _, _, path in order for h in [recognize(sphinx, path)]}

    assert verdicts(items) == verdicts(items[::-1])


def test_speech_after_the_command_rejects_it(sphinx, audio) -> None:
    """Words or a stop release after the command ("finish it", "finished") mean the
    utterance is not the bare command."""
    for word in ("finish it", "finish now", "finished"):
        items = speechgen.corpus([word], speechgen.some_voices(6), audio)
        taken = [v.label for _, v, path in items if recognize(sphinx, path).command == "finish"]
        assert not taken, f"{word!r} taken for finish: {taken}"


@pytest.mark.slow
def test_other_commands_are_recognized(sphinx, audio) -> None:
    words = ["repeat", "problem", "i cannot", "help"]
    items = speechgen.corpus(words, speechgen.some_voices(8), audio)
    heard = {w: [] for w in words}
    for word, _, path in items:
        heard[word].append(recognize(sphinx, path).command)
    expected = {"repeat": "repeat", "problem": "problem", "i cannot": "problem", "help": "help"}
    for word, commands in heard.items():
        wrong = [c for c in commands if c not in (None, expected[word])]
        assert not wrong, f"{word!r} taken for {wrong}"
    # "help" and "i cannot" recall is a known gap.
    for word in ("repeat", "problem"):
        rate = heard[word].count(expected[word]) / len(heard[word])
        assert rate >= 0.75, f"{word!r} recognized in {rate:.0%} only: {heard[word]}"


def test_silence_yields_no_utterance(sphinx, tmp_path) -> None:
    quiet = speechgen.silence(tmp_path / "quiet.wav", 2.0)
    assert sphinx.listen(PcmSource.from_wav(quiet).chunks(), timeout_s=1.0) is None
    assert recognize(sphinx, quiet).command is None


def test_a_deep_voice_is_heard_not_dropped_as_a_breath(sphinx, tmp_path) -> None:
    """espeak-ng's announcer speaks at 37-83 Hz: under a pitch floor of 80 Hz its words had
    too few voiced frames and were dropped like breaths."""
    voice = speechgen.Voice("espeak", "en-gb-x-gbcwmd+announcer", 125)
    wav = speechgen.Item("finish", voice, speechgen.Condition()).render(tmp_path)
    sphinx.new_stream()
    assert sphinx.listen(PcmSource.from_wav(wav).chunks()) is not None


def test_tts_output_is_understood(tmp_path) -> None:
    """The HMI's own voice (a 22.05 kHz pyttsx3 WAV from `shopfloor say`) is resampled and
    understood. Rendered in a fresh process and heard by a fresh recognizer: the decoder's
    cepstral mean adapts across utterances, and a clean TTS file right after the noisy
    corpus is not what a microphone stream looks like."""
    wav = tmp_path / "finish.wav"
    run = subprocess.run([*SHOPFLOOR, "say", "finish", "--out", str(wav)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert recognize(make_recognizer(), wav).command == "finish"


def test_cli_hear_reads_a_stream_and_prints_json(audio) -> None:
    wav = speechgen.synthesize("finish", speechgen.Voice("flite", "slt", 1.0),
                               audio / "cli-finish.wav")
    with open(wav, "rb") as f:
        run = subprocess.run([*SHOPFLOOR, "hear", "-", "--json"], stdin=f, capture_output=True,
                             text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["command"] == "finish" and result["text"] == "finish"
    assert result["latency_ms"] > 0


def test_cli_hear_rejects_a_non_wav(tmp_path) -> None:
    bogus = tmp_path / "notes.wav"
    bogus.write_text("not audio")
    run = subprocess.run([*SHOPFLOOR, "hear", str(bogus)], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode != 0
    assert "not a PCM WAV" in run.stderr and "Traceback" not in run.stderr


def test_vosk_without_a_model_names_what_is_missing(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv(VOSK_MODEL_ENV, raising=False)
    with pytest.raises(ShopfloorError, match=VOSK_MODEL_ENV):
        make_recognizer("vosk")
    missing = tmp_path / "vosk-model-small-en-us"
    monkeypatch.setenv(VOSK_MODEL_ENV, str(missing))
    with pytest.raises(ShopfloorError, match=f"vosk model not found at {missing}"):
        make_recognizer("vosk")
    with pytest.raises(ShopfloorError, match="unknown speech backend"):
        make_recognizer("whisper")
    run = subprocess.run([*SHOPFLOOR, "hear", str(tmp_path / "x.wav"), "--backend", "vosk",
                          "--vosk-model", str(missing)], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode != 0 and "Traceback" not in run.stderr


@pytest.mark.skipif(not os.environ.get(VOSK_MODEL_ENV),
                    reason=f"no vosk model: set {VOSK_MODEL_ENV} to a model directory "
                    "(e.g. vosk-model-small-en-us) to run the real vosk test")
def test_vosk_with_a_real_model(audio) -> None:
    vosk = make_recognizer("vosk")
    voices = speechgen.some_voices(6)
    finish = speechgen.corpus(["finish"], voices, audio)
    hits = sum(recognize(vosk, p).command == "finish" for _, _, p in finish)
    assert hits >= 0.8 * len(finish)
    for word, _, path in speechgen.corpus(["fish", "the weather is nice today"], voices, audio):
        assert recognize(vosk, path).command != "finish", word
