"""The speech HMI: a `Responder` for the human agent proxy that talks to the worker.

For each order it speaks the phrased order, listens, and answers the proxy: succeeded on
"finish", failed on "problem"/"cannot", says the order again on "repeat", explains on
"help", and re-prompts after a stretch of silence. It confirms what it heard ("Got it,
finished.") so the worker knows the system moved on, asks back about an answer that only
sounds like a command ("Did you say finish?"), and after a few unclear turns hands the
order to a fallback HMI (the console or the worker screen). Audio comes from a microphone or,
for headless runs and tests, from a directory of WAVs where each order consumes the next.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from agents.human import PROBLEM_REASON, FinishGate, FinishRefused, Responder
from agents.protocol import Outcome
from hmi.asr.recognizer import Recognizer
from hmi.audio import (
    AudioSource,
    MicrophoneSource,
    WavDirectory,
)
from hmi.console import ConsoleResponder
from hmi.phrasing import Phrasebook, order_request
from hmi.tts import Speaker
from runtime.bus.messages import Command

log = logging.getLogger(__name__)


@dataclass
class Exchange:
    """One line of the dialogue, kept for tests and the journal: who said what. A worker's
    line also keeps the command it only sounded like (`candidate`) and why that was not
    taken (`doubt`), so a confirmation turn can be traced."""

    speaker: str  # "hmi" or "worker"
    text: str
    command: str | None = None
    candidate: str | None = None
    doubt: str = ""
    latency_ms: float | None = None  # end of speech -> recognition, for a worker's line


# The commands that settle an order, and what a confirmed one becomes.
SETTLING = ("finish", "problem")


class SpeechResponder:
    """Speaks orders and waits for the worker's spoken answer.

    `next_audio` returns the audio for the next order (the same live microphone every time,
    or the next WAV of a directory); None means there is no more input, and the order fails.
    `silence_s` is how long to wait (in audio time) before re-prompting; after
    `max_prompts` unanswered prompts the order fails, so nothing waits forever.

    An answer that sounds like "finish" (or "problem") but is not verified is not ignored:
    as the phrasebook's `dialogue` says for that command, the HMI asks "Did you say
    finish? Say yes or no." (or asks for the word again). A verified "yes", or the command
    itself verified, settles it; "no" drops it. After the configured number of questions
    without a verified answer the order goes to `fallback`, another Responder (the console
    or the worker screen), so a worker the recognizer cannot hear is never stuck.
    """

    def __init__(self, speaker: Speaker, recognizer: Recognizer,
                 next_audio: Callable[[], AudioSource | None],
                 phrasebook: Phrasebook | None = None, silence_s: float = 30.0,
                 max_prompts: int = 3, addressee: str = "Worker",
                 fallback: Responder | None = None) -> None:
        self.speaker = speaker
        self.recognizer = recognizer
        self.next_audio = next_audio
        self.phrasebook = phrasebook or Phrasebook()
        self.silence_s = silence_s
        self.max_prompts = max_prompts
        self.addressee = addressee
        self.fallback = fallback or ConsoleResponder(self.phrasebook, addressee=addressee)
        self.dialogue: list[Exchange] = []
        self._cancel = threading.Event()
        self._source: AudioSource | None = None
        self._handed_over = False

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        """Give one order and block until it is answered, unanswered or cancelled. The
        order is delivered once it has been spoken; the audio listened to is taken after
        that (a live microphone opens its stream then, a WAV directory gives the next file),
        so nothing said before the order can answer it."""
        gate = gate or FinishGate(cmd)
        text = self.phrasebook.order(order_request(cmd), self.addressee)
        self._say(text)
        delivery = gate.deliver("speech")
        source = self.next_audio()
        if source is None:
            return Outcome(False, "no audio input left for the worker's answer")
        if source is not self._source:
            self.recognizer.new_stream()
        self._source = source
        chunks = source.chunks()
        prompts = 0
        pending: str | None = None  # the command being confirmed
        questions = 0  # confirmation questions asked for it
        while not self._cancel.is_set():
            if gate.left() <= 0:
                self._say(self.phrasebook.reply("timed_out"))
                return gate.timed_out()
            expect = frozenset({"yes", "no", pending}) if pending else frozenset()
            heard = self.recognizer.listen(chunks, self.silence_s, expect)
            if self._cancel.is_set():
                break
            if heard is None:  # silence until the timeout, or the input ended
                prompts += 1
                if prompts >= self.max_prompts:
                    return Outcome(False, f"no answer from the worker after {prompts} prompts")
                self._say(self.phrasebook.reply("reprompt"))
                continue
            self.dialogue.append(Exchange("worker", heard.text, heard.command, heard.candidate,
                                          heard.doubt, heard.latency_ms))
            log.info("heard %r -> %s (candidate %s: %s; %.0f ms)", heard.text, heard.command,
                     heard.candidate, heard.doubt or "-", heard.latency_ms)
            command = heard.command
            if pending is not None:
                if command in ("yes", pending):
                    return self._settle(pending, gate, delivery.nonce, heard.text, "confirmed")
                if command == "no":
                    pending, questions = None, 0
                    self._say(self.phrasebook.reply("confirm.no"))
                    continue
                if command is None:  # still unclear: ask again, or hand over
                    if questions >= self.phrasebook.confirmation(pending).turns:
                        return self._hand_over(cmd, gate)
                    questions += 1
                    self._ask(pending, again=heard.candidate != pending)
                    continue
                pending, questions = None, 0  # another command: the question is moot
            if command in SETTLING:
                return self._settle(command, gate, delivery.nonce, heard.text, "verified")
            if command is None and heard.candidate in SETTLING:
                policy = self.phrasebook.confirmation(heard.candidate)
                if policy.mode != "off":
                    pending, questions = heard.candidate, 1
                    self._ask(pending)
                    continue
            if command == "repeat":
                self._say(text)
            else:  # "help", a stray yes/no, or speech that is not a command
                self._say(self.phrasebook.reply("help"))
        return Outcome(False, "order cancelled")

    def _ask(self, command: str, again: bool = False) -> None:
        """Ask back about an unverified command, as its dialogue policy says."""
        mode = self.phrasebook.confirmation(command).mode
        key = f"again.{command}" if mode == "repeat" else f"ask.{command}"
        self._say(self.phrasebook.reply("unclear") if again and mode == "yes-no"
                  else self.phrasebook.reply(key))

    def _settle(self, command: str, gate: FinishGate, nonce: str, transcript: str,
                confidence: str) -> Outcome:
        """A verified finish (through the gate, with what was heard) or problem."""
        if command == "finish":
            try:
                outcome = gate.finish(nonce, gate.agent, transcript=transcript,
                                      confidence=confidence)
            except FinishRefused as err:
                log.warning("finish not taken: %s", err)
                if gate.left() <= 0:  # the order timed out while the worker spoke
                    self._say(self.phrasebook.reply("timed_out"))
                    return gate.timed_out()
                # Delivered anew while this channel was asking (the worker screen took
                # it): a yes to the old question answers nothing.
                self._say(self.phrasebook.reply("not_taken"))
                return Outcome(False, f"finish not taken: {err}")
            self._say(self.phrasebook.reply("confirm.finish"))
            return outcome
        self._say(self.phrasebook.reply("confirm.problem"))
        return Outcome(False, PROBLEM_REASON)

    def _hand_over(self, cmd: Command, gate: FinishGate) -> Outcome:
        """The voice did not get through: the fallback HMI takes this order (and delivers
        it anew: only a finish on the fallback counts from then on)."""
        self._say(self.phrasebook.reply("fallback"))
        self._handed_over = True
        try:
            return self.fallback.order(cmd, gate)
        finally:
            self._handed_over = False

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping), on the fallback too."""
        self._cancel.set()
        if self._source is not None:
            self._source.close()
        cancel = getattr(self.fallback, "cancel", None)
        if self._handed_over and callable(cancel):
            cancel()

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
