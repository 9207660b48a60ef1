"""The speech HMI: a `Responder` for the human agent proxy that talks to the worker.

For each order it speaks the phrased order, listens, and answers the proxy: succeeded on
"finish", failed on "problem"/"cannot", says the order again on "repeat", explains on
"help", and re-prompts after a stretch of silence. It confirms what it heard ("Got it,
finished.") so the worker knows the system moved on. Audio comes from a microphone or,
for headless runs and tests, from a directory of WAVs where each order consumes the next.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from agents.human import PROBLEM_REASON
from agents.protocol import Outcome
from hmi.asr import Recognizer, make_recognizer
from hmi.audio import (
    AudioSource,
    DeviceSink,
    DirectorySink,
    MicrophoneSource,
    WavDirectory,
    find_input_device,
)
from hmi.phrasing import OrderRequest, Phrasebook
from hmi.tts import Pyttsx3Speaker, Speaker
from runtime.bus import Command

log = logging.getLogger(__name__)


def order_request(cmd: Command) -> OrderRequest:
    """What to say for a bus command: the dispatcher's details, renamed to what the
    templates speak (a part's kind reads better than its instance id; coordinates are
    never read out)."""
    d = cmd.details
    others = [a for a in cmd.agents if a != cmd.agent]
    details: dict[str, Any] = {
        "part": d.get("kind") or d.get("part"),
        "location": d.get("location"),
        "from": d.get("from"),
        "to": d.get("to"),
        "base": d.get("host"),
        "partner": others or None,
    }
    return OrderRequest(cmd.action, cmd.role, {k: v for k, v in details.items() if v})


@dataclass
class Exchange:
    """One line of the dialogue, kept for tests and the journal: who said what."""

    speaker: str  # "hmi" or "worker"
    text: str
    command: str | None = None


class SpeechResponder:
    """Speaks orders and waits for the worker's spoken answer.

    `next_audio` returns the audio for the next order (the same live microphone every time,
    or the next WAV of a directory); None means there is no more input, and the order fails.
    `silence_s` is how long to wait (in audio time) before re-prompting; after
    `max_prompts` unanswered prompts the order fails, so nothing waits forever.
    """

    def __init__(self, speaker: Speaker, recognizer: Recognizer,
                 next_audio: Callable[[], AudioSource | None],
                 phrasebook: Phrasebook | None = None, silence_s: float = 30.0,
                 max_prompts: int = 3, addressee: str = "Worker") -> None:
        self.speaker = speaker
        self.recognizer = recognizer
        self.next_audio = next_audio
        self.phrasebook = phrasebook or Phrasebook()
        self.silence_s = silence_s
        self.max_prompts = max_prompts
        self.addressee = addressee
        self.dialogue: list[Exchange] = []
        self._cancel = threading.Event()
        self._source: AudioSource | None = None

    def order(self, cmd: Command) -> Outcome:
        """Give one order and block until it is answered, unanswered or cancelled."""
        text = self.phrasebook.order(order_request(cmd), self.addressee)
        self._say(text)
        source = self.next_audio()
        if source is None:
            return Outcome(False, "no audio input left for the worker's answer")
        if source is not self._source:
            self.recognizer.new_stream()
        self._source = source
        chunks = source.chunks()
        prompts = 0
        while not self._cancel.is_set():
            heard = self.recognizer.listen(chunks, self.silence_s)
            if self._cancel.is_set():
                break
            if heard is None:  # silence until the timeout, or the input ended
                prompts += 1
                if prompts >= self.max_prompts:
                    return Outcome(False, f"no answer from the worker after {prompts} prompts")
                self._say(self.phrasebook.reply("reprompt"))
                continue
            self.dialogue.append(Exchange("worker", heard.text, heard.command))
            log.info("heard %r -> %s (%.0f ms)", heard.text, heard.command, heard.latency_ms)
            if heard.command == "finish":
                self._say(self.phrasebook.reply("confirm.finish"))
                return Outcome(True)
            if heard.command == "problem":
                self._say(self.phrasebook.reply("confirm.problem"))
                return Outcome(False, PROBLEM_REASON)
            if heard.command == "repeat":
                self._say(text)
            else:  # "help", or speech that is not a command: explain what to say
                self._say(self.phrasebook.reply("help"))
        return Outcome(False, "order cancelled")

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping)."""
        self._cancel.set()
        if self._source is not None:
            self._source.close()

    def _say(self, text: str) -> None:
        self.dialogue.append(Exchange("hmi", text))
        self.speaker.say(text)


def microphone_input(device: int | None = None) -> Callable[[], AudioSource]:
    """Every order listens on the same live microphone."""
    mic = MicrophoneSource(device)
    return lambda: mic


def directory_input(directory: str) -> Callable[[], AudioSource | None]:
    """Each order consumes the next WAV of `directory` (sorted by name)."""
    return WavDirectory(directory).next_source


def build_responder(phrasebook: Phrasebook, *, console: bool = False,
                    audio_in: str | None = None, audio_out: str | None = None,
                    backend: str = "pocketsphinx", vosk_model: str | None = None,
                    silence_s: float = 30.0, console_out: Any = None) -> Any:
    """Speech when there is audio in (a WAV directory or a microphone), else the console.

    A machine without an input device falls back to the console with one notice, so a
    headless cell still runs; the speech stack is only loaded when it will be used.
    `console_out` is where a console writes (default stdout; the daemon keeps its stdout
    for its report and passes stderr).
    """
    from hmi.console import ConsoleResponder

    if console:
        return ConsoleResponder(phrasebook, stdout=console_out)
    if audio_in is not None:
        next_audio = directory_input(audio_in)
    else:
        device = find_input_device()
        if device is None:
            print("shopfloor hmi: no audio input device found; using the text console",
                  file=sys.stderr, flush=True)
            return ConsoleResponder(phrasebook, stdout=console_out)
        next_audio = microphone_input(device)
    sink = DirectorySink(audio_out) if audio_out else DeviceSink()
    return SpeechResponder(Pyttsx3Speaker(sink), make_recognizer(backend, vosk_model),
                           next_audio, phrasebook, silence_s=silence_s)
