"""Speech in: the worker's spoken commands, recognized offline.

One `Recognizer` interface, two real backends: pocketsphinx (its wheel ships an en-us
model, so it works out of the box; the default) and vosk (production; the model directory
comes from configuration or `SHOPFLOOR_VOSK_MODEL`). A voice activity endpointer cuts the
stream into utterances; each utterance is decoded while it is spoken, so the only wait after
the worker stops talking is the endpointer's decision window plus the final search.

Out-of-grammar speech is rejected, never mapped to the nearest command: the decoders see
the command words *and* a background vocabulary, so "finished?", "fish" or a sentence
decode as what they are, and only an utterance that is exactly a command phrase counts.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

from hmi.audio import CHUNK_SECONDS, SAMPLE_RATE, AudioSource
from runtime.errors import ShopfloorError

# Spoken phrase -> command. Several phrases may mean one command.
PHRASES: dict[str, str] = {
    "finish": "finish",
    "repeat": "repeat",
    "problem": "problem",
    "cannot": "problem",
    "i cannot": "problem",
    "help": "help",
}
BACKENDS = ("pocketsphinx", "vosk")
VOSK_MODEL_ENV = "SHOPFLOOR_VOSK_MODEL"


@dataclass(frozen=True)
class Recognition:
    """What the worker said: the command (None if not a command), the words, and the delay
    from the end of speech to this event in milliseconds."""

    command: str | None
    text: str
    latency_ms: float

    def to_json(self) -> dict:
        """Plain dict for `--json` output and bus events."""
        return asdict(self)


def command_for(text: str) -> str | None:
    """The command an utterance is, or None: the whole utterance must be a command phrase."""
    words = re.sub(r"[^a-z' ]+", " ", text.lower()).split()
    return PHRASES.get(" ".join(words))


class Decoder(Protocol):
    """One backend's incremental decoder for a single utterance."""

    def start(self) -> None:
        """Begin a new utterance."""
        ...

    def feed(self, pcm: bytes) -> None:
        """Add 16 kHz mono int16 speech."""
        ...

    def finish(self) -> str:
        """End the utterance and return the recognized words (may be empty)."""
        ...


class Recognizer:
    """Endpointing plus a backend decoder: turns an audio stream into `Recognition`s.

    `listen` consumes a shared chunk iterator, so a caller can wait, re-prompt and listen
    again on the same microphone or file stream.
    """

    def __init__(self, decoder: Decoder, vad_window: float = 0.2,
                 preroll_s: float = 0.25) -> None:
        from pocketsphinx import Endpointer  # the VAD is backend independent

        self.decoder = decoder
        self._endpointer = Endpointer(window=vad_window, sample_rate=SAMPLE_RATE,
                                      frame_length=CHUNK_SECONDS)
        self._frame_s = self._endpointer.frame_length
        self._frame_bytes = self._endpointer.frame_bytes
        self._preroll = preroll_s
        # Raw frames of the last VAD window plus pre-roll, as (end time, frame).
        self._recent: deque[tuple[float, bytes]] = deque(
            maxlen=int((vad_window + preroll_s) / self._frame_s) + 2)
        self._pending = b""
        self._position = 0.0  # seconds of audio consumed so far

    def listen(self, chunks: Iterator[bytes], timeout_s: float | None = None
               ) -> Recognition | None:
        """The next utterance, or None if no speech starts within `timeout_s` of audio
        (or the stream ends). Timeouts count audio time, so file tests are deterministic.

        The decoder gets the raw audio from a little before the VAD's speech start to the
        moment it declares the end, not the VAD's trimmed speech: clipped word edges cost
        exactly the final consonants ("finish" / "finished") that tell commands apart.
        """
        speaking = False
        deadline = None if timeout_s is None else self._position + timeout_s
        for frame in self._frames(chunks):
            self._position += self._frame_s
            self._recent.append((self._position, frame))
            was_speaking = self._endpointer.in_speech
            speech = self._endpointer.process(frame)
            if speaking:
                self.decoder.feed(frame)
            elif speech is not None and not was_speaking:
                speaking = True
                self.decoder.start()
                onset = self._endpointer.speech_start - self._preroll
                for end, old in self._recent:
                    if end > onset:
                        self.decoder.feed(old)
            elif deadline is not None and self._position >= deadline:
                return None
            if speaking and not self._endpointer.in_speech:
                return self._result(self._position - self._endpointer.speech_end)
        if speaking:  # stream ended mid-utterance: that is the end of speech
            self._endpointer.end_stream(self._pending)
            if self._pending:
                self.decoder.feed(self._pending)
            self._pending = b""
            return self._result(0.0)
        return None

    def recognize(self, source: AudioSource, timeout_s: float | None = None) -> Recognition:
        """The first utterance of a source; an empty Recognition if there is no speech."""
        heard = self.listen(source.chunks(), timeout_s)
        return heard or Recognition(None, "", 0.0)

    def _result(self, decision_delay_s: float) -> Recognition:
        t0 = time.perf_counter()
        text = self.decoder.finish()
        search_ms = (time.perf_counter() - t0) * 1000
        # Audio after the last word that the endpointer needed, plus the final search.
        latency = max(0.0, decision_delay_s) * 1000 + search_ms
        return Recognition(command_for(text), text, round(latency, 1))

    def _frames(self, chunks: Iterator[bytes]) -> Iterator[bytes]:
        """Re-block arbitrary chunks into exact VAD frames; keeps the remainder for later."""
        for chunk in chunks:
            self._pending += chunk
            while len(self._pending) >= self._frame_bytes:
                frame = self._pending[: self._frame_bytes]
                self._pending = self._pending[self._frame_bytes :]
                yield frame


class PocketsphinxDecoder:
    """pocketsphinx in two passes over each utterance.

    1. Search: a unigram language model of the command words plus the most frequent words
       of the shipped en-us model, so that other speech has somewhere to go.
       `command_prior` is each command word's share of the probability mass.
    2. Verification, only when pass 1 found a command: a grammar of that command word and
       its *cohort*: the background words that sound nearly the same (phone edit distance
       of at most `cohort_distance`: "finished", "fish", "fine" for "finish"). The command
       stands only if it beats its whole cohort on the same audio, so a near miss is
       rejected, not taken for the nearest command.
    """

    def __init__(self, background_words: int = 3000, command_prior: float = 0.05,
                 cohort_distance: int = 2, cache_dir: str | Path | None = None) -> None:
        from pocketsphinx import Config
        from pocketsphinx import Decoder as PsDecoder

        # Dither: WAVs from files and TTS hold digital silence, whose log energy breaks the
        # features at utterance edges; a microphone's noise floor never does that.
        config = Config(loglevel="FATAL", dither=True, seed=1)  # fixed seed: reproducible
        cache = Path(cache_dir or os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
        cache = cache / "shopfloor"
        background = _background(config, background_words)
        cohorts = _cohorts(config["dict"], background, cohort_distance, cache)
        config["lm"] = str(_command_lm(config, background, command_prior, cache))
        try:
            self._decoder = PsDecoder(config)
        except RuntimeError as err:
            raise ShopfloorError(f"pocketsphinx could not load its model: {err}") from err
        self._search = self._decoder.current_search()
        for word, cohort in cohorts.items():
            alternatives = " | ".join([word, *cohort])
            self._decoder.add_jsgf_string(
                f"verify_{word}", f"#JSGF V1.0;\ngrammar v;\npublic <w> = {alternatives};\n")
        self._pcm = bytearray()

    def start(self) -> None:
        self._pcm.clear()
        self._decoder.start_utt()

    def feed(self, pcm: bytes) -> None:
        self._pcm += pcm
        self._decoder.process_raw(pcm, False, False)

    def finish(self) -> str:
        text = self._end()
        command = command_for(text)
        if command is None:
            return text
        word = text.split()[-1]  # "i cannot" is verified on "cannot"
        self._decoder.activate_search(f"verify_{word}")
        try:
            self._decoder.start_utt()
            self._decoder.process_raw(bytes(self._pcm), False, True)
            verdict = self._end()
        finally:
            self._decoder.activate_search(self._search)
        return text if verdict == word else verdict or text + "?"

    def _end(self) -> str:
        self._decoder.end_utt()
        hyp = self._decoder.hyp()
        return hyp.hypstr if hyp is not None else ""


def _cohorts(dict_path: str, candidates: list[str], distance: int, cache: Path
             ) -> dict[str, list[str]]:
    """For each command word, the candidate words within `distance` phone edits of it, or
    fewer for short words (homophones excluded: no recognizer can tell them apart).
    Cached as JSON."""
    path = cache / f"cohorts-v2-{len(candidates)}-{distance}.json"
    if path.exists():
        return json.loads(path.read_text(encoding="utf-8"))
    wanted = set(candidates) | {w for phrase in PHRASES for w in phrase.split()}
    prons: dict[str, list[tuple[str, ...]]] = {}
    with open(dict_path, encoding="utf-8") as f:
        for line in f:
            head, *phones = line.split()
            word = head.split("(")[0]
            if word in wanted:
                prons.setdefault(word, []).append(tuple(phones))
    cohorts = {}
    for target in sorted({w for phrase in PHRASES for w in phrase.split() if len(w) > 1}):
        own = prons[target]
        # Short words get fewer edits: two edits of "help" (4 phones) reach "hill" and "fell".
        limit = min(distance, (min(len(o) for o in own) + 1) // 3)
        cohorts[target] = sorted(
            word for word in candidates
            if not any(v in own for v in prons.get(word, []))  # homophone
            and any(_within(v, o, limit) for v in prons.get(word, []) for o in own)
        )
    _write_atomic(path, json.dumps(cohorts))
    return cohorts


def _within(a: tuple[str, ...], b: tuple[str, ...], limit: int) -> bool:
    """Whether the phone edit distance of a and b is at most `limit` (early exit)."""
    if abs(len(a) - len(b)) > limit:
        return False
    row = list(range(len(b) + 1))
    for i, pa in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, pb in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (pa != pb))
        if min(row) > limit:
            return False
    return row[-1] <= limit


def _background(config, count: int) -> list[str]:
    """The `count` most frequent plain words of the shipped en-us model, commands excluded:
    what a worker might plausibly say instead of a command."""
    from pocketsphinx import LogMath, NGramModel

    command_words = {w for phrase in PHRASES for w in phrase.split()}
    lm = NGramModel(config, LogMath(), config["lm"])
    with open(config["dict"], encoding="utf-8") as f:
        vocab = {line.split(maxsplit=1)[0] for line in f if line.strip()}
    words = (w for w in vocab if w.isalpha() and w not in command_words)
    return sorted(words, key=lambda w: (-lm.prob([w]), w))[:count]


def _command_lm(config, background: list[str], command_prior: float, cache: Path) -> Path:
    """Write (once, cached) the ARPA unigram model for commands plus background words."""
    from pocketsphinx import LogMath, NGramModel

    path = cache / f"commands-{len(background)}-{command_prior:g}.arpa"
    if path.exists():
        return path
    command_words = sorted({w for phrase in PHRASES for w in phrase.split()})
    logmath = LogMath()
    lm = NGramModel(config, logmath, config["lm"])
    probs = {w: logmath.exp(lm.prob([w])) for w in background}
    end_mass = 0.05
    rest = 1.0 - end_mass - command_prior * len(command_words)
    if rest <= 0:
        raise ShopfloorError(f"command_prior {command_prior} leaves no mass for other words")
    total = sum(probs.values())
    lines = ["\\data\\", f"ngram 1={len(background) + len(command_words) + 2}", "",
             "\\1-grams:", "-99.0000 <s>", f"{math.log10(end_mass):.4f} </s>"]
    lines += [f"{math.log10(command_prior):.4f} {w}" for w in command_words]
    lines += [f"{math.log10(rest * probs[w] / total):.4f} {w}" for w in background]
    lines += ["", "\\end\\", ""]
    _write_atomic(path, "\n".join(lines))
    return path


def _write_atomic(path: Path, text: str) -> None:
    """Cache files appear whole or not at all, so parallel workers never read half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


class VoskDecoder:
    """vosk (Kaldi) restricted to the command words, with `[unk]` catching everything else,
    so out-of-grammar speech comes back as unknown instead of the nearest command."""

    def __init__(self, model_path: str | Path | None = None) -> None:
        path = resolve_vosk_model(model_path)
        import vosk

        vosk.SetLogLevel(-1)
        try:
            self._model = vosk.Model(str(path))
        except Exception as err:  # vosk raises a bare Exception on a bad model directory
            raise ShopfloorError(f"vosk could not load the model at {path}: {err}") from err
        words = sorted({w for phrase in PHRASES for w in phrase.split()})
        self._grammar = json.dumps(sorted(PHRASES) + words + ["[unk]"])
        self._rec = None

    def start(self) -> None:
        import vosk

        self._rec = vosk.KaldiRecognizer(self._model, SAMPLE_RATE, self._grammar)

    def feed(self, pcm: bytes) -> None:
        self._rec.AcceptWaveform(pcm)

    def finish(self) -> str:
        # "[unk]" stays in the text, so an utterance with unknown words is no command.
        return json.loads(self._rec.FinalResult()).get("text", "")


def resolve_vosk_model(model_path: str | Path | None = None) -> Path:
    """The vosk model directory from the argument or `SHOPFLOOR_VOSK_MODEL`, checked early
    so a missing model is one clear line naming the path, not a Kaldi crash."""
    raw = model_path or os.environ.get(VOSK_MODEL_ENV)
    if not raw:
        raise ShopfloorError(
            f"vosk needs a model directory: pass --vosk-model or set {VOSK_MODEL_ENV} "
            "(download one from the vosk model list, e.g. vosk-model-small-en-us)"
        )
    path = Path(raw).expanduser()
    if not (path / "am").is_dir() and not (path / "final.mdl").exists():
        raise ShopfloorError(f"vosk model not found at {path} (no am/ directory there)")
    return path


def make_recognizer(backend: str = "pocketsphinx", vosk_model: str | Path | None = None
                    ) -> Recognizer:
    """The recognizer for a backend name, as chosen by config or `--backend`."""
    if backend == "pocketsphinx":
        return Recognizer(PocketsphinxDecoder())
    if backend == "vosk":
        return Recognizer(VoskDecoder(vosk_model))
    raise ShopfloorError(f"unknown speech backend {backend!r}; choose {' or '.join(BACKENDS)}")
