"""The speech HMI: a `Responder` for the human agent proxy that talks to the worker.

For each order it speaks the phrased order, listens, and answers the proxy: succeeded on
"finish", failed on "problem"/"cannot", says the order again on "repeat", explains on
"help", and re-prompts after a stretch of silence. It confirms what it heard ("Got it,
finished.") so the worker knows the system moved on. Audio comes from a microphone or,
for headless runs and tests, from a directory of WAVs where each order consumes the next.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from agents.human import PROBLEM_REASON
from agents.protocol import Outcome
from hmi.asr.recognizer import Recognizer
from hmi.audio import (
    AudioSource,
    MicrophoneSource,
    WavDirectory,
)
from hmi.phrasing import Phrasebook, order_request
from hmi.tts import Speaker
from runtime.bus.messages import Command

log = logging.getLogger(__name__)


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
