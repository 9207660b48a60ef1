"""The recognizer: a voice activity endpointer cuts the audio stream into utterances, and a
backend decoder turns each into words.

Two real backends: pocketsphinx (its wheel ships an en-us model, so it works out of the
box; the default) and vosk (production; the model directory comes from configuration or
`SHOPFLOOR_VOSK_MODEL`). Each utterance is decoded while it is spoken, so the only wait
after the worker stops talking is the endpointer's decision window plus the final search.

Out-of-grammar speech is rejected, never mapped to the nearest command: the decoders see
the command words *and* a background vocabulary, so "finished?", "fish" or a sentence
decode as what they are, and only an utterance that is exactly a command phrase counts.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from hmi.asr import BACKENDS, NOISE_DOUBT, PHRASES, Enrolled, Hypothesis
from hmi.asr.frontend import NoiseSuppressor, voiced
from hmi.audio import CHUNK_SECONDS, SAMPLE_RATE, AudioSource, PcmSource
from runtime.errors import ShopfloorError

if TYPE_CHECKING:
    from hmi.phrasing import Phrasebook

MIN_VOICED_FRAMES = 6  # 60 ms of voice: less is not a word


@dataclass(frozen=True)
class Recognition:
    """What the worker said: the verified command (None if not a command), the words, the
    delay from the end of speech to this event in milliseconds, and a command the words
    sound like but that is not verified (`candidate`, with the `doubt`), which the HMI
    asks back about."""

    command: str | None
    text: str
    latency_ms: float
    candidate: str | None = None
    doubt: str = ""

    def to_json(self) -> dict:
        """Plain dict for `--json` output and bus events."""
        return asdict(self)


class Decoder(Protocol):
    """One backend's incremental decoder for a single utterance."""

    def start(self) -> None:
        """Begin a new utterance."""
        ...

    def feed(self, pcm: bytes) -> None:
        """Add 16 kHz mono int16 speech."""
        ...

    def finish(self) -> Hypothesis:
        """End the utterance and return the verdict on it."""
        ...

    def expect(self, commands: frozenset[str]) -> None:
        """What the HMI just asked for (e.g. yes/no after "did you say finish?"); empty:
        any command. A decoder may verify the expected answers against each other."""
        ...

    def enrol(self, profile: Enrolled | None) -> None:
        """The worker's enrolled voice profile (None: nobody's); a decoder may use it."""
        ...


class EndpointOnly:
    """A decoder that decodes nothing: the recognizer's endpointer still cuts the
    utterance (`Recognizer.last_utterance`), at a fraction of a decode's cost."""

    def start(self) -> None:
        pass

    def feed(self, pcm: bytes) -> None:
        pass

    def finish(self) -> Hypothesis:
        return Hypothesis("")

    def expect(self, commands: frozenset[str]) -> None:
        pass

    def enrol(self, profile: Enrolled | None) -> None:
        pass


def first_utterance(pcm: bytes, recognizer: Recognizer | None = None) -> bytes | None:
    """What a decoder would get of a recording: its first utterance as the front end and
    the endpointer cut it (None: no speech in it). `recognizer`: one to reuse, best one
    made on `EndpointOnly`."""
    recognizer = recognizer or Recognizer(EndpointOnly())
    recognizer.new_stream()
    if recognizer.listen(PcmSource(pcm).chunks()) is None:
        return None
    return recognizer.last_utterance


class Recognizer:
    """Endpointing plus a backend decoder: turns an audio stream into `Recognition`s.

    `listen` consumes a shared chunk iterator, so a caller can wait, re-prompt and listen
    again on the same microphone or file stream.
    """

    def __init__(self, decoder: Decoder, vad_window: float = 0.2,
                 preroll_s: float = 0.25, frontend: NoiseSuppressor | None = None) -> None:
        self.decoder = decoder
        self.frontend = frontend or NoiseSuppressor()
        self._profile: Enrolled | None = None
        self._utterance = bytearray()
        self._vad_window = vad_window
        self._preroll = preroll_s
        self.new_stream()

    def new_stream(self) -> None:
        """Forget the previous stream: the VAD's state and the pre-roll frames. Call it when
        the audio source changes, or a new file would start with the last one's tail."""
        # The VAD is pocketsphinx's but backend independent. Imported here, so that
        # importing this module (hmi.node does, for the console too) loads no decoder.
        from pocketsphinx import Endpointer

        self._endpointer = Endpointer(window=self._vad_window, sample_rate=SAMPLE_RATE,
                                      frame_length=CHUNK_SECONDS)
        self._frame_s = self._endpointer.frame_length
        self._frame_bytes = self._endpointer.frame_bytes
        # Raw frames of the last VAD window plus pre-roll, as (end time, frame).
        self._recent: deque[tuple[float, bytes]] = deque(
            maxlen=int((self._vad_window + self._preroll) / self._frame_s) + 2)
        self._pending = b""
        self._position = 0.0  # seconds of audio consumed so far
        self.frontend.reset()

    def listen(self, chunks: Iterator[bytes], timeout_s: float | None = None,
               expect: frozenset[str] = frozenset()) -> Recognition | None:
        """The next utterance, or None if no speech starts within `timeout_s` of audio
        (or the stream ends). Timeouts count audio time, so file tests are deterministic.

        The decoder gets the raw audio from a little before the VAD's speech start to the
        moment it declares the end, not the VAD's trimmed speech: clipped word edges cost
        exactly the final consonants ("finish" / "finished") that tell commands apart.
        `expect` says what was just asked for (yes/no after a confirmation question).
        """
        speaking = False
        self.decoder.expect(expect)
        deadline = None if timeout_s is None else self._position + timeout_s
        for frame in self._frames(chunks):
            self._position += self._frame_s
            self._recent.append((self._position, frame))
            was_speaking = self._endpointer.in_speech
            speech = self._endpointer.process(frame)
            if speaking:
                self._feed(frame)
            elif speech is not None and not was_speaking:
                speaking = True
                self.decoder.start()
                self._utterance.clear()
                onset = self._endpointer.speech_start - self._preroll
                for end, old in self._recent:
                    if end > onset:
                        self._feed(old)
            elif deadline is not None and self._position >= deadline:
                return None
            if speaking and not self._endpointer.in_speech:
                if voiced(bytes(self._utterance)).sum() < MIN_VOICED_FRAMES:
                    # A breath, a click, a knock: no voice in it, so no answer. The
                    # decoder's utterance is closed and the next sound is listened for.
                    self.decoder.finish()
                    speaking = False
                    continue
                return self._result(self._position - self._endpointer.speech_end)
        if speaking:  # stream ended mid-utterance: that is the end of speech
            if self._pending:  # the endpointer cannot take an empty last frame
                self._endpointer.end_stream(self._pending)
                self._feed(self._pending)
            self._pending = b""
            return self._result(0.0)
        return None

    def recognize(self, source: AudioSource, timeout_s: float | None = None,
                  expect: frozenset[str] = frozenset()) -> Recognition:
        """The first utterance of a source; an empty Recognition if there is no speech."""
        self.new_stream()
        heard = self.listen(source.chunks(), timeout_s, expect)
        return heard or Recognition(None, "", 0.0)

    @property
    def profile(self) -> Enrolled | None:
        """An enrolled worker's voice (`hmi.asr.enrolment.VoiceProfile`): it may confirm a
        candidate that passed every check but was heard in too much noise, never create
        one or overrule a check; the decoder gets it too (its embeddings feed the learned
        detector's enrolled fusion, `hmi.asr.fusion`)."""
        return self._profile

    @profile.setter
    def profile(self, profile: Enrolled | None) -> None:
        self._profile = profile
        self.decoder.enrol(profile)

    @property
    def last_utterance(self) -> bytes:
        """The audio of the last utterance as the decoder heard it (for enrolment)."""
        return bytes(self._utterance)

    def _feed(self, frame: bytes) -> None:
        self._utterance += frame
        self.decoder.feed(frame)

    def _result(self, decision_delay_s: float) -> Recognition:
        t0 = time.perf_counter()
        verdict = self.decoder.finish()
        if (verdict.doubt == NOISE_DOUBT and self.profile is not None
                and self.profile.confirms(verdict.candidate, bytes(self._utterance))):
            verdict = Hypothesis(verdict.text, verdict.candidate, None,
                                 f"{verdict.doubt}; matches {self.profile.worker}'s enrolled voice")
        search_ms = (time.perf_counter() - t0) * 1000
        # Audio after the last word that the endpointer needed, plus the final search.
        latency = max(0.0, decision_delay_s) * 1000 + search_ms
        return Recognition(verdict.command, verdict.text, round(latency, 1), verdict.candidate,
                           verdict.doubt)

    def _frames(self, chunks: Iterator[bytes]) -> Iterator[bytes]:
        """Re-block arbitrary chunks into exact VAD frames; keeps the remainder for later."""
        for chunk in chunks:
            self._pending += self.frontend.process(chunk)
            while len(self._pending) >= self._frame_bytes:
                frame = self._pending[: self._frame_bytes]
                self._pending = self._pending[self._frame_bytes :]
                yield frame


def make_recognizer(backend: str = "pocketsphinx", vosk_model: str | Path | None = None,
                    phrases: Mapping[str, str] | None = None, background: Sequence[str] = (),
                    finish_detector: bool = True) -> Recognizer:
    """The recognizer for a backend name, as chosen by config or `--backend`. `phrases`
    (spoken phrase -> command, from the phrasebook) and `background` (its words that are no
    command) make the vosk grammar; pocketsphinx ships an en-us model only and hears the
    English phrases against its own background vocabulary. `finish_detector` (on, as in
    the shipped phrasebook) lets the learned English "finish" detector take what the
    pocketsphinx checks leave in doubt, fused with an enrolled worker's word embeddings
    (`hmi.asr.fusion`) when the profile has them."""
    # Each backend module loads its engine and model tables: import only the one asked for.
    if backend == "pocketsphinx":
        if phrases is not None and dict(phrases) != PHRASES:
            raise ShopfloorError("pocketsphinx hears the English command phrases only; use "
                                 "the vosk backend with a model of the phrasebook's language")
        from hmi.asr.detector import load_detector
        from hmi.asr.fusion import load_fusion
        from hmi.asr.pocketsphinx_decoder import PocketsphinxDecoder

        return Recognizer(PocketsphinxDecoder(
            detector=load_detector() if finish_detector else None,
            fusion=load_fusion() if finish_detector else None))
    if backend == "vosk":
        from hmi.asr.vosk_decoder import VoskDecoder

        return Recognizer(VoskDecoder(vosk_model, phrases or PHRASES, background))
    raise ShopfloorError(f"unknown speech backend {backend!r}; choose {' or '.join(BACKENDS)}")


def recognizer_for(book: Phrasebook, backend: str | None = None,
                   vosk_model: str | Path | None = None) -> Recognizer:
    """The recognizer a phrasebook's `speech` settings ask for, with its phrases and
    background words; a `backend` or `vosk_model` given on the command line wins."""
    return make_recognizer(backend or book.speech("backend") or "pocketsphinx",
                           vosk_model or book.speech("model"), book.commands, book.background,
                           book.speech("finish_detector") is True)
