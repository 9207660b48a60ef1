"""The pocketsphinx backend: a command search against a background vocabulary, then a
verification of the command against the words that sound like it.

pocketsphinx's wheel ships an en-us model, so this backend works out of the box.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pocketsphinx import Config, LogMath, NGramModel
from pocketsphinx import Decoder as PsDecoder

from hmi.asr import (
    COMMAND_WORDS,
    NOISE_DOUBT,
    PHRASES,
    STRICT,
    Enrolled,
    Hypothesis,
    command_for,
)
from hmi.asr.detector import FinishDetector
from hmi.asr.frontend import voiced
from hmi.asr.fusion import EnrolledFusion
from hmi.audio import SAMPLE_RATE
from runtime.errors import ShopfloorError

ANSWERS = frozenset({"yes", "no"})  # what a confirmation question expects
# The answer grammar. "yeah", "yep" and "nope" are left out: with them a tenth of the yeses
# came out "nope" or "yeah"-"no" splits on the tuning corpus, while pass 1 still hears them
# and the grammar names them "yes". "not" is in it for "not yet", which is a no.
ANSWER_GRAMMAR = ("yes", "no", "not")
NEGATIVE_ANSWERS = frozenset({"no", "not"})  # a false no only drops a question
# A yes is one stretch of voice ("not yet" has two: its /t/ closure splits them): voiced
# 10 ms frames within STRETCH_DB of the peak, runs of at least STRETCH_FRAMES, gaps shorter
# than STRETCH_GAP merged. Tuning corpus: 248 of 250 yeses one stretch, 102 of 125 "not yet"
# two.
STRETCH_DB, STRETCH_FRAMES, STRETCH_GAP = 20.0, 5, 6
# The /s/ of "yes": unvoiced 10 ms frames, within SIBILANT_WINDOW frames after the last
# stretch of voice, whose 3.5-7.8 kHz band stands SIBILANT_DB over its own floor (10th
# percentile) and no more than 3 dB under the band below. At least SIBILANT_FRAMES of them.
# Tuning data (sets v1-v4 and the tuning corpus): 91 % of the yeses, none of 495 noes.
SIBILANT_DB, SIBILANT_FRAMES, SIBILANT_WINDOW = 8.0, 3, 30
STRICT_WORDS = frozenset(w for p, c in PHRASES.items() if c in STRICT for w in p.split())
# A first pass of more words than this is a sentence ("I will finish it later"): no
# candidate, whatever command word is in it.
CANDIDATE_WORDS = 3
ANSWER_WORDS = 2  # pass 1 may split a yes in two ("feet each"); "not yet" is two words
# A pass 1 of at most SCAN_WORDS words, none a command, and at most SCAN_STRETCHES stretches
# of voice is word-length: it may be a "finish" pass 1 missed.
SCAN_WORDS, SCAN_STRETCHES = 2, 2
# The learned detector may take a "finish" candidate of at most this many pass-1 words
# ("fish in", "feed each"); more is a phrase, and "finish it now" must be asked about.
DETECT_WORDS = 2
AWAITED = "finish"  # the answer an order waits for
FRAME_SAMPLES = SAMPLE_RATE // 100  # pocketsphinx decodes 10 ms frames
# Noise floor feed() adds, in LSB (standard deviation; about -70 dBFS): a microphone's
# floor is far above it, but a TTS file's digital silence would otherwise reach the
# features, whose log energy breaks on exact zeros.
DITHER = 10.0
STOPS = frozenset({"B", "D", "G", "K", "P", "T"})  # phones with a closure and a release
# Levels in dB under the utterance's loudest 10 ms frame, so that they hold at any noise
# level once the front end has taken the steady noise out. A word of pass 1 that never comes
# within FAINT_DB of the peak is noise the decoder named ("finish if"). After the command,
# voiced sound within AFTER_DB of the peak for AFTER_FRAMES frames is more speech; a click
# or a breath (no voice in either) is not.
FAINT_DB, AFTER_DB, AFTER_FRAMES = 24.0, 18.0, 4
# The "one stretch of sound" check for a word without stops: it went quiet (GAP_DB under
# the peak) and sound came back, RISE_DB over the quietest point so far for RISE_FRAMES
# frames, within CLOSURE_FRAMES, as a stop's closure and release do ("finished": the /t/
# release rises 18 dB out of its closure, while a true "finish" only decays). Later sound
# is another event, which pass 1 hears as a word if it is one.
GAP_DB, RISE_DB, RISE_FRAMES, CLOSURE_FRAMES = 26.0, 8.0, 2, 15
# A strict command is taken on its own only where the voice stands this far over the noise
# left after the front end; in more noise the cohort check lost "punish", "banish",
# "vanished" and "finished" on the tuning data, so there the HMI asks back. At 20 dB SNR the
# level reached 38.8 dB on the tuning data, in the quiet room never less than 43.9.
CLEAR_DB = 41.0
TRIM_FRAMES = 15  # verification hears 150 ms past pass 1's last word, enough for a /t/
QUIET_FRAMES = 10  # the utterance's quietest 100 ms: the room without the worker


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

    With a learned `detector` (`hmi.asr.detector`; none by default), a "finish" those
    checks leave in doubt (a rival won the verification, pass 1 heard another word, too
    much noise) is taken after all when the detector scores the utterance over its
    threshold and pass 1 heard no more than a word or two; otherwise it stays a candidate,
    and the HMI asks back. With a `fusion` (`hmi.asr.fusion`) and an enrolled worker whose
    profile holds word embeddings (`enrol`), that score is the fusion of the detector's
    with the candidate's cosine to the worker's own "finish" samples instead.
    """

    def __init__(self, background_words: int = 3000, command_prior: float = 0.07,
                 cohort_distance: int = 2, cohort_vocabulary: int = 30000,
                 command_weight: float = 2.0,
                 cache_dir: str | Path | None = None,
                 detector: FinishDetector | None = None,
                 fusion: EnrolledFusion | None = None) -> None:
        # No built-in dither: its random stream runs on across utterances, so a verdict
        # would depend on what was heard before. feed() dithers with a per-utterance seed.
        config = Config(loglevel="FATAL", dither=False, fwdflat=False, bestpath=False)
        cache = Path(cache_dir or os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
        cache = cache / "shopfloor"
        unigrams = _unigrams(config)
        # Other words, most frequent first: what a worker might say instead of a command.
        ranked = sorted((w for w in unigrams if w not in COMMAND_WORDS),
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
        self._continuous = {w for w in strict
                            if not STOPS & set((self._decoder.lookup_word(w) or "").split())}
        self._decoder.add_jsgf_string(
            "verify_answer",
            f"#JSGF V1.0;\ngrammar a;\npublic <w> = {' | '.join(ANSWER_GRAMMAR)};\n")
        self._detector, self._fusion = detector, fusion
        self._enrolled: Enrolled | None = None
        self._expect: frozenset[str] = frozenset()
        self._pcm = bytearray()
        self._shape: _Contour | None = None  # of self._pcm, made once it is asked for
        self._dither = np.random.default_rng(1)

    def expect(self, commands: frozenset[str]) -> None:
        self._expect = commands

    def enrol(self, profile: Enrolled | None) -> None:
        self._enrolled = profile
        if profile is not None and self._fusion is not None and self._detector is not None:
            from hmi.asr.embedding import load_embedder

            load_embedder()  # now, not on the worker's first finish (half a second)

    def start(self) -> None:
        self._pcm.clear()
        self._shape = None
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
        self._shape = None
        self._decoder.process_raw(pcm, False, False)

    def finish(self) -> Hypothesis:
        self._end()
        words, end_frame = self._heard_words()
        text = " ".join(words)
        if not words:  # voice, but pass 1 named no word: verification hears it all
            end_frame = len(self._pcm) // (2 * FRAME_SAMPLES)
        if ANSWERS <= self._expect and len(words) <= ANSWER_WORDS and command_for(
                text) in (None, *ANSWERS) and not any(
                self._trigger.get(w) in STRICT_WORDS for w in words):
            # Asked "did you say finish?", a short answer that is no other command is heard
            # with the answer grammar: a no whatever pass 1 made of it, a yes only if pass
            # 1 heard one too.
            return self._answered(self._answer(text, end_frame))
        triggered = [self._trigger[w] for w in words if w in self._trigger]
        if len(words) > CANDIDATE_WORDS:
            return Hypothesis(text)
        if not triggered:
            if len(words) > SCAN_WORDS:
                return Hypothesis(text)
            return self._detected(self._scan(text), len(words))
        # The command word pass 1 points at: the command itself if it was heard, else the
        # first word that sounds like one ("punish", "finish if" -> finish).
        word = next((w for w in words if w in COMMAND_WORDS and w in self._trigger), triggered[0])
        target = next(PHRASES[p] for p in PHRASES if word in p.split())
        return self._detected(self._checked(text, word, target, end_frame), len(words))

    def _checked(self, text: str, word: str, target: str, end_frame: int) -> Hypothesis:
        """The verification of `target` (its command `word` pointed at by pass 1)."""
        verdict, span = self._verify(f"verify_{word}", end_frame)
        if command_for(verdict) != target:
            return Hypothesis(text, None, target, f"sounds like {verdict or 'nothing'!r}")
        if command_for(text) != target:
            return Hypothesis(text, None, target, f"first pass heard {text!r}")
        if target in STRICT and not self._alone(word, span):
            return Hypothesis(text, None, target, "a sound after the word")
        if target in STRICT and self._contour().peak < CLEAR_DB:
            return Hypothesis(text, None, target, NOISE_DOUBT)
        return Hypothesis(text, target)

    def _detected(self, verdict: Hypothesis, words: int) -> Hypothesis:
        """A "finish" candidate of at most DETECT_WORDS pass-1 words, taken when the
        learned detector scores it over its threshold; any other verdict as it is."""
        if self._detector is None or verdict.candidate != AWAITED or words > DETECT_WORDS:
            return verdict
        pcm = bytes(self._pcm)
        score = self._detector.score(pcm)
        cosine = (self._enrolled.similarity(AWAITED, pcm)
                  if self._enrolled is not None and self._fusion is not None else None)
        if self._fusion is None or cosine is None:
            return self._vouched(verdict, AWAITED, score, self._detector.threshold,
                                 "taken by the detector")
        if self._fusion.detector_alone and score >= self._fusion.detector_threshold:
            return self._vouched(verdict, AWAITED, score, self._fusion.detector_threshold,
                                 "taken by the detector")
        return self._vouched(verdict, AWAITED, self._fusion.score(score, cosine),
                             self._fusion.threshold,
                             f"taken by the detector ({score:.2f}) with "
                             f"{self._enrolled.worker}'s enrolled voice (cosine {cosine:.2f}), "
                             "rank-sum")

    def _answered(self, verdict: Hypothesis) -> Hypothesis:
        """An answer the decoder left in doubt, taken as yes when the learned detector
        scores it over its yes threshold; a verified answer as it is."""
        if self._detector is None or verdict.command is not None:
            return verdict
        return self._vouched(verdict, "yes", self._detector.yes_score(bytes(self._pcm)),
                             self._detector.yes_threshold, "yes by the detector")

    @staticmethod
    def _vouched(verdict: Hypothesis, command: str, score: float, threshold: float,
                 how: str) -> Hypothesis:
        """`verdict` as `command` when the detector's `score` reaches `threshold` (the
        score goes into the doubt, for `shopfloor hear --json`); else as it is."""
        if score < threshold:
            return verdict
        return Hypothesis(verdict.text, command, None, f"{verdict.doubt}; {how} ({score:.2f})")

    def _scan(self, text: str) -> Hypothesis:
        """A short utterance in which pass 1 found no command ("feed each", "huge" or "and"
        for some voices' "finish" in noise). During an order "finish" is the answer the HMI
        waits for, so a word-length answer it cannot place is asked back about, as a person
        would ("did you say finish?"); it is never taken as the command, and only a verified
        yes settles it."""
        if _stretches(self._contour()) > SCAN_STRETCHES:
            return Hypothesis(text)
        return Hypothesis(text, None, AWAITED, f"first pass heard {text or 'no word'!r}")

    def _verify(self, search: str, end_frame: int) -> tuple[str, list[tuple[int, int]]]:
        """The words of `search` (a verification grammar) on this utterance, and the frame
        spans of those words (not of fillers)."""
        self._decoder.activate_search(search)
        try:
            self._fresh_utterance()
            self._decoder.process_raw(self._quieted_after(end_frame + TRIM_FRAMES), False, True)
            words = self._end()
            span = [(s.start_frame, s.end_frame) for s in self._decoder.seg() or ()
                    if not s.word.startswith(("<", "[", "+"))]
            return words, span
        finally:
            self._decoder.activate_search(self._search)

    def _answer(self, text: str, end_frame: int) -> Hypothesis:
        """The answer to "did you say ...?": yes or no, heard with the answer grammar
        whatever pass 1 made of it. Two choices that share hardly a sound need no wide
        cohort; a false "yes" would also need a false candidate before it."""
        verdict, _ = self._verify("verify_answer", end_frame)
        shape = self._contour()
        hiss = _sibilant_frames(bytes(self._pcm), shape) >= SIBILANT_FRAMES
        if verdict in NEGATIVE_ANSWERS:
            # A no ends in voice ("no") or a short burst ("not"); one that ends in a hiss
            # is a yes the grammar misnamed, or no clear answer: the HMI asks again.
            if hiss:
                return Hypothesis(text, None, None, f"sounds like {verdict!r}, ends like yes")
            return Hypothesis(text, "no")
        if verdict != "yes":
            return Hypothesis(text, None, None, "answer sounds like nothing")
        if not hiss:
            # The grammar must name something; for one voice it named "no" "yes" ten times
            # in twelve (set v4). A yes must also end in its /s/, which no "no" has.
            return Hypothesis(text, None, None, "sounds like yes, but no /s/")
        if _stretches(shape) != 1:
            # "not yet" heard as "yes": a yes must be all that was said; the HMI asks again.
            return Hypothesis(text, None, None, "more than a yes")
        return Hypothesis(text, "yes")

    def _quieted_after(self, frame: int) -> bytes:
        """The utterance with everything from `frame` on replaced by its own quietest
        frames: a breath or click after the word must not pull the verification towards
        "finished" or "fitted", and the decoder still hears the word end in silence."""
        cut = frame * FRAME_SAMPLES * 2
        pcm = bytes(self._pcm)
        if cut >= len(pcm):
            return pcm
        step = FRAME_SAMPLES * 2
        quietest = np.sort(np.argsort(self._contour().level)[:QUIET_FRAMES])
        quiet = b"".join(pcm[i * step : (i + 1) * step] for i in quietest) or b"\0\0"
        rest = len(pcm) - cut
        return pcm[:cut] + (quiet * (rest // len(quiet) + 1))[:rest]

    def _heard_words(self) -> tuple[list[str], int]:
        """Pass 1's words, less those that are no speech: too faint, or without a voiced
        frame (in machine noise, or for a breath after the command, the decoder names the
        sound: "finish if", "finish that"), and the frame where the last of them ends."""
        shape = self._contour()
        level, voice = shape.level, shape.voice
        if not level.size:
            return [], 0
        peak = shape.peak
        words, end = [], 0
        for seg in self._decoder.seg() or ():
            if seg.word.startswith(("<", "[", "+")):
                continue  # fillers
            frames = level[seg.start_frame : seg.end_frame + 1]
            with_voice = voice[seg.start_frame : seg.end_frame + 1].any()
            if frames.size and frames.max() >= peak - FAINT_DB and with_voice:
                words.append(seg.word.split("(")[0])
                end = seg.end_frame
        return words, end

    def _alone(self, word: str, span: list[tuple[int, int]], guard: int = 3) -> bool:
        """Whether the strict command was all that was said. Two signs of more speech:
        sound after the aligned phrase (`guard` frames of slack) close to the voice's level
        for longer than a click, and, for a word without stop consonants ("finish" is one
        stretch of sound), sound that comes back within a stop's closure after it went
        quiet: the closure and release of "finished", the /s/ and /p/ of "spanish". The
        aligner often stretches the word over such a release, so the second check does not
        trust the alignment.
        """
        shape = self._contour()
        level = shape.level
        if not level.size:
            return False
        peak = shape.peak
        if span:
            start = span[-1][1] + 1 + guard
            after = (level[start:] >= peak - AFTER_DB) & shape.voice[start:]
            if np.count_nonzero(after) >= AFTER_FRAMES:
                return False
        if word in self._continuous:
            loud = np.flatnonzero(level > peak - 10.0)
            after = level[loud[0] :]
            quiet = np.flatnonzero(after < peak - GAP_DB)
            if quiet.size:
                window = after[quiet[0] : quiet[0] + CLOSURE_FRAMES]
                rise = window - np.minimum.accumulate(window)
                if np.count_nonzero(rise >= RISE_DB) >= RISE_FRAMES:
                    return False
        return True

    def _contour(self) -> _Contour:
        """The utterance's frame levels and voicing, computed once for all the checks."""
        if self._shape is None:
            self._shape = _Contour.of(bytes(self._pcm))
        return self._shape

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
    key = zlib.crc32(" ".join(sorted(COMMAND_WORDS)).encode())
    path = cache / f"cohorts-v4-{key:08x}-{len(candidates)}-{distance}-{'r' if rhymes else 'e'}.json"
    if path.exists():
        return json.loads(path.read_text(encoding="utf-8"))
    wanted = set(candidates) | COMMAND_WORDS
    prons: dict[str, list[tuple[str, ...]]] = {}
    with open(dict_path, encoding="utf-8") as f:
        for line in f:
            head, *phones = line.split()
            word = head.split("(")[0]
            if word in wanted:
                prons.setdefault(word, []).append(tuple(phones))
    cohorts = {}
    for target in sorted(w for w in COMMAND_WORDS if len(w) > 1):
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


def _unigrams(config: Config) -> dict[str, float]:
    """The plain words of the shipped en-us dictionary and their unigram probabilities
    under its language model: how often a worker might say each one."""
    logmath = LogMath()
    lm = NGramModel(config, logmath, config["lm"])
    with open(config["dict"], encoding="utf-8") as f:
        vocab = {line.split(maxsplit=1)[0] for line in f if line.strip()}
    return {w: logmath.exp(lm.prob([w])) for w in vocab if w.isalpha()}


def _command_lm(background: dict[str, float], command_prior: float, cache: Path) -> Path:
    """Write (once, cached) the ARPA unigram model for commands plus background words
    (word -> unigram probability)."""
    key = zlib.crc32(" ".join(sorted(COMMAND_WORDS)).encode())
    path = cache / f"commands-{key:08x}-{len(background)}-{command_prior:g}.arpa"
    if path.exists():
        return path
    command_words = sorted(COMMAND_WORDS)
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


@dataclass(frozen=True)
class _Contour:
    """An utterance's 10 ms frames: energy over its floor (`_frame_levels`) and voicing
    (`frontend.voiced`), the same length."""

    level: np.ndarray
    voice: np.ndarray

    @classmethod
    def of(cls, pcm: bytes) -> _Contour:
        return cls(_frame_levels(pcm), voiced(pcm))

    @property
    def peak(self) -> float:
        return float(self.level.max()) if self.level.size else 0.0

    @property
    def strong(self) -> np.ndarray:
        """Voiced frames within STRETCH_DB of the peak: the syllables, not their tails."""
        return self.voice & (self.level >= self.peak - STRETCH_DB)


def _sibilant_frames(pcm: bytes, shape: _Contour) -> int:
    """How many frames of a hiss (an /s/, see SIBILANT_DB) follow the last voice in `pcm`."""
    n = shape.level.size
    on = shape.strong
    if n == 0 or not on.any():
        return 0
    x = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    x = np.concatenate([x, np.zeros(2 * FRAME_SAMPLES)])
    frames = np.lib.stride_tricks.sliding_window_view(x, 2 * FRAME_SAMPLES)[::FRAME_SAMPLES][:n]
    power = np.abs(np.fft.rfft(frames * np.hanning(2 * FRAME_SAMPLES), axis=1)) ** 2
    freqs = np.fft.rfftfreq(2 * FRAME_SAMPLES, 1 / SAMPLE_RATE)
    high = 10 * np.log10(power[:, (freqs >= 3500) & (freqs <= 7800)].sum(1) + 1.0)
    low = 10 * np.log10(power[:, (freqs >= 100) & (freqs < 3500)].sum(1) + 1.0)
    last = np.flatnonzero(on)[-1]
    after = slice(last + 1, last + 1 + SIBILANT_WINDOW)
    hiss = (high[after] >= np.percentile(high, 10) + SIBILANT_DB) & (
        high[after] >= low[after] - 3.0) & ~shape.voice[after]
    return int(np.count_nonzero(hiss))


def _stretches(shape: _Contour) -> int:
    """How many stretches of voice an utterance holds (see STRETCH_DB): one for a single
    syllable."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], shape.strong.astype(np.int8), [0]])))
    runs: list[list[int]] = []
    for start, end in zip(edges[::2], edges[1::2]):
        if runs and start - runs[-1][1] < STRETCH_GAP:
            runs[-1][1] = end
        else:
            runs.append([start, end])
    return sum(end - start >= STRETCH_FRAMES for start, end in runs)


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
