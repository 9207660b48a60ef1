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

import numpy as np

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
# Commands whose false accept is unsafe get the strict verification (see PocketsphinxDecoder).
STRICT = frozenset({"finish"})
FRAME_SAMPLES = SAMPLE_RATE // 100  # pocketsphinx decodes 10 ms frames
# Noise floor feed() adds, in LSB (standard deviation; about -70 dBFS): a microphone's
# floor is far above it, but a TTS file's digital silence would otherwise reach the
# features, whose log energy breaks on exact zeros.
DITHER = 10.0
STOPS = frozenset({"B", "D", "G", "K", "P", "T"})  # phones with a closure and a release
# Levels in dB above the utterance's noise floor for the "one stretch of sound" check,
# measured on the synthetic corpus: speech is over 25 dB; once a true "finish" has fallen
# under 15 dB it never rises past 13.4 dB again, while the release of "finished" after its
# closure reaches 17-29 dB.
ONSET_DB, GAP_DB, RESUME_DB = 25.0, 15.0, 16.0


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
        self.decoder = decoder
        self._vad_window = vad_window
        self._preroll = preroll_s
        self.new_stream()

    def new_stream(self) -> None:
        """Forget the previous stream: the VAD's state and the pre-roll frames. Call it when
        the audio source changes, or a new file would start with the last one's tail."""
        from pocketsphinx import Endpointer  # the VAD is backend independent

        self._endpointer = Endpointer(window=self._vad_window, sample_rate=SAMPLE_RATE,
                                      frame_length=CHUNK_SECONDS)
        self._frame_s = self._endpointer.frame_length
        self._frame_bytes = self._endpointer.frame_bytes
        # Raw frames of the last VAD window plus pre-roll, as (end time, frame).
        self._recent: deque[tuple[float, bytes]] = deque(
            maxlen=int((self._vad_window + self._preroll) / self._frame_s) + 2)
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
        self.new_stream()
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
    2. Verification, when pass 1 found a command or a word that sounds like one: a grammar
       of the command's phrases and its *cohort*, the background words at most
       `cohort_distance` phone edits away ("finished", "fish" for "finish"). The command
       stands only if it beats its whole cohort on the same audio.

    A *strict* command (`STRICT`: "finish", the one whose false accept silently marks
    unfinished work done) is held to more:

    - its cohort is drawn from the `cohort_vocabulary` most frequent words and adds the
      rhymes ("punish", "spanish"); each rival is weighted by its frequency relative to
      the command, and the command by `command_weight`, so a rare word must fit the audio
      much better than the command to win, a common one only somewhat better;
    - it must be all that was said (`_alone`): no sound after the aligned phrase, and for
      a word without stop consonants, no sound starting again after it went quiet.
      pocketsphinx's en-us model scores a weak final /t/ as silence, so on words alone
      "finished" fits the command better than itself; the energy contour shows the
      closure and the release.

    The other commands keep the lighter check, which misses fewer of them; a false
    "repeat" or "problem" costs only a repetition or a replan.
    """

    def __init__(self, background_words: int = 3000, command_prior: float = 0.1,
                 cohort_distance: int = 2, cohort_vocabulary: int = 30000,
                 command_weight: float = 2.0, isolation_db: float = 6.0,
                 cache_dir: str | Path | None = None) -> None:
        from pocketsphinx import Config
        from pocketsphinx import Decoder as PsDecoder

        # No built-in dither: its random stream runs on across utterances, so a verdict
        # would depend on what was heard before. feed() dithers with a per-utterance seed.
        config = Config(loglevel="FATAL", dither=False)
        cache = Path(cache_dir or os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
        cache = cache / "shopfloor"
        unigrams = _unigrams(config)
        command_words = {w for phrase in PHRASES for w in phrase.split()}
        # Other words, most frequent first: what a worker might say instead of a command.
        ranked = sorted((w for w in unigrams if w not in command_words),
                        key=lambda w: (-unigrams[w], w))
        cohorts = _cohorts(config["dict"], ranked[:background_words], cohort_distance,
                           rhymes=False, cache=cache)
        strict = {w for phrase, cmd in PHRASES.items() if cmd in STRICT for w in phrase.split()}
        wide = _cohorts(config["dict"], ranked[:cohort_vocabulary], cohort_distance,
                        rhymes=True, cache=cache)
        cohorts.update({w: wide[w] for w in strict})
        background = {w: unigrams[w] for w in ranked[:background_words]}
        config["lm"] = str(_command_lm(background, command_prior, cache))
        try:
            self._decoder = PsDecoder(config)
        except RuntimeError as err:
            raise ShopfloorError(f"pocketsphinx could not load its model: {err}") from err
        self._search = self._decoder.current_search()
        # Pass-1 word -> the command word whose verification it triggers.
        self._trigger = {w: word for word, cohort in cohorts.items() for w in cohort}
        self._trigger.update({word: word for word in cohorts})
        for word, cohort in cohorts.items():
            phrases = [p for p in PHRASES if word in p.split()]
            # A strict command's rivals are weighted by how common they are next to it
            # (a rare "yiddish" must sound far more like the audio than a common "fish").
            if word in strict:
                rivals = [(w, max(unigrams[w] / unigrams[word], 1e-6)) for w in cohort]
                weight = command_weight
            else:
                rivals, weight = [(w, 1.0) for w in cohort], 1.0
            alternatives = " | ".join([*(f"/{weight:g}/ {p}" for p in phrases),
                                       *(f"/{r:.6f}/ {w}" for w, r in rivals)])
            self._decoder.add_jsgf_string(
                f"verify_{word}", f"#JSGF V1.0;\ngrammar v;\npublic <w> = {alternatives};\n")
        self._isolation_db = isolation_db
        self._continuous = {w for w in strict
                            if not STOPS & set((self._decoder.lookup_word(w) or "").split())}
        self._pcm = bytearray()
        self._dither = np.random.default_rng(1)

    def start(self) -> None:
        self._pcm.clear()
        self._dither = np.random.default_rng(1)
        self._fresh_utterance()

    def _fresh_utterance(self) -> None:
        # Reset the feature state (noise estimate, cepstral mean): left to adapt across
        # utterances, it made one recording's verdict depend on what was heard before it.
        self._decoder.reinit_feat()
        self._decoder.start_utt()

    def feed(self, pcm: bytes) -> None:
        samples = np.frombuffer(pcm, dtype=np.int16).astype(np.int32)
        samples += np.round(self._dither.normal(0.0, DITHER, samples.size)).astype(np.int32)
        pcm = np.clip(samples, -32768, 32767).astype(np.int16).tobytes()
        self._pcm += pcm
        self._decoder.process_raw(pcm, False, False)

    def finish(self) -> str:
        text = self._end()
        words = text.split()
        word = self._trigger.get(words[-1]) if words else None
        if word is None or (command_for(text) is None and len(words) > 1):
            return text
        self._decoder.activate_search(f"verify_{word}")
        try:
            self._fresh_utterance()
            self._decoder.process_raw(bytes(self._pcm), False, True)
            verdict = self._end()
            span = [(s.start_frame, s.end_frame) for s in self._decoder.seg()
                    if not s.word.startswith(("<", "[", "+"))]  # words, not fillers
        finally:
            self._decoder.activate_search(self._search)
        if command_for(verdict) is None:
            return verdict or text + "?"
        if command_for(verdict) in STRICT and not self._alone(word, span):
            return verdict + " [unk]"  # something more was said
        return verdict

    def _alone(self, word: str, span: list[tuple[int, int]], guard: int = 3) -> bool:
        """Whether the strict command was all that was said. Two signs of more speech:
        sound after the aligned phrase (`guard` frames of slack) more than `isolation_db`
        above the noise floor, and, for a word without stop consonants ("finish" is one
        stretch of sound), sound that starts again after it went quiet: the closure and
        release of "finished", the /s/ and /p/ of "spanish". The aligner often stretches
        the word over such a release, so the second check does not trust the alignment.
        """
        level = _frame_levels(bytes(self._pcm))
        if span and level[span[-1][1] + 1 + guard :].max(initial=0.0) >= self._isolation_db:
            return False
        if word in self._continuous:
            loud = np.flatnonzero(level > ONSET_DB)
            if loud.size:
                after = level[loud[0] :]
                quiet = np.flatnonzero(after < GAP_DB)
                if quiet.size and after[quiet[0] :].max() >= RESUME_DB:
                    return False
        return True

    def _end(self) -> str:
        self._decoder.end_utt()
        hyp = self._decoder.hyp()
        return hyp.hypstr if hyp is not None else ""


def _cohorts(dict_path: str, candidates: list[str], distance: int, rhymes: bool, cache: Path
             ) -> dict[str, list[str]]:
    """For each command word, the candidate words that sound nearly like it: within
    `distance` phone edits (fewer for short words) or, with `rhymes`, sharing its last three
    phones with at most two phones more or less. Homophones are excluded: no recognizer can
    tell them apart. Cached as JSON."""
    path = cache / f"cohorts-v3-{len(candidates)}-{distance}-{'r' if rhymes else 'e'}.json"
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
            if word != target and not any(v in own for v in prons.get(word, []))  # homophone
            and any(_within(v, o, limit) or (rhymes and _rhymes(v, o))
                    for v in prons.get(word, []) for o in own)
        )
    _write_atomic(path, json.dumps(cohorts))
    return cohorts


def _rhymes(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Same last three phones and a similar length: "spanish" and "punish" for "finish"."""
    return len(b) >= 3 and a[-3:] == b[-3:] and abs(len(a) - len(b)) <= 2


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


def _unigrams(config) -> dict[str, float]:
    """The plain words of the shipped en-us dictionary and their unigram probabilities
    under its language model: how often a worker might say each one."""
    from pocketsphinx import LogMath, NGramModel

    logmath = LogMath()
    lm = NGramModel(config, logmath, config["lm"])
    with open(config["dict"], encoding="utf-8") as f:
        vocab = {line.split(maxsplit=1)[0] for line in f if line.strip()}
    return {w: logmath.exp(lm.prob([w])) for w in vocab if w.isalpha()}


def _command_lm(background: dict[str, float], command_prior: float, cache: Path) -> Path:
    """Write (once, cached) the ARPA unigram model for commands plus background words
    (word -> unigram probability)."""
    path = cache / f"commands-{len(background)}-{command_prior:g}.arpa"
    if path.exists():
        return path
    command_words = sorted({w for phrase in PHRASES for w in phrase.split()})
    probs = background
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


def _frame_levels(pcm: bytes) -> np.ndarray:
    """Energy of each 10 ms frame in dB above the utterance's noise floor (its 10th
    percentile: an utterance carries pre-roll and trailing silence)."""
    samples = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    frames = len(samples) // FRAME_SAMPLES
    if frames == 0:
        return np.zeros(0)
    power = (samples[: frames * FRAME_SAMPLES].reshape(frames, FRAME_SAMPLES) ** 2).mean(1)
    level = 10 * np.log10(power + 1.0)
    return level - np.percentile(level, 10)
