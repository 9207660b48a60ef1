"""Train the learned "finish" check (`hmi/asr/detector.py`) and write its weights.

    .venv/bin/pip install torch        # training only; the runtime is numpy
    .venv/bin/python -m tools.train_finish_detector [--samples N] [--epochs E] [--out PATH]
    .venv/bin/python -m tools.train_finish_detector --recalibrate   # thresholds only

1. *Voices*: espeak-ng accent+variant pairs at 110-230 wpm (English accents, and a few
   other languages' voices speaking English, as a worker with an accent would), flite
   kal/kal16/rms/slt/awb and festival kal/ked/HTS slt, pitch-shifted by sox by at most
   PITCH_LIMIT cents. Nothing of the frozen held-out set (`tests/corpora/held_out_v11.json`)
   is used: not its engines (v10's and v11's neural voices are none of this tool's), not its
   espeak-ng variants or languages nor its other voices shifted further than PITCH_LIMIT
   (where a set has them), and none of its distractor words but "finished" and
   "finishing", which the issue names.
2. *Audio*: each utterance under noise of this tool's own (pink plus a hum of random
   harmonics at 50 or 60 Hz, 6-30 dB SNR, or a quiet room), not the generator the
   benchmark's sets use, now and then in a reverberant room or through a tilted
   microphone, with a breath or click after it now and then; then through the
   recognizer's own front end and endpointer, so the network sees what the decoder sees.
3. *Training*: the classes are "finish" alone, the words that sound like it and "finish"
   inside a phrase, other short answers, "yes" and "no" (the answer to "did you say
   finish?"), with words a yes may be taken for. Voices are split 85/15 into training and
   validation; the weights with the lowest validation loss are kept. `--models` networks
   are trained from successive seeds.
4. *Thresholds and choice*: the tuning corpora (`speechgen`'s test set and sets v1-v10),
   and each trial's answer, go through the real recognizer. For each network alone, and
   for all of them averaged, the finish threshold is the highest score of any distractor,
   plus a margin; the yes threshold the highest yes score of anything that is not a yes
   (every "no", the trials). Every negative counts, not only those the decoder handed to
   the detector in this noise draw: in another draw, or a later turn, the decoder may
   doubt what it verified here (a "no" with a hiss of noise after it; set v1's "did you
   finish the box" was taken so in its fourth turn, by a yes threshold set over the
   doubted noes alone). On that data it takes nothing for "finish" or "yes". The choice
   that then takes the most tuning "finish" trials in one turn (then the most yeses) is
   written. `--recalibrate` sets the thresholds of the shipped networks anew (after the
   tuning data grew) without training.

Progress goes to stderr; `--json` prints the summary as JSON.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import pickle
import random
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import fftconvolve, lfilter

from hmi.asr.detector import (
    CLASSES,
    FINISH_CLASS,
    FRAMES,
    MELS,
    NO_CLASS,
    WEIGHTS,
    YES_CLASS,
    FinishDetector,
    features,
)
from hmi.asr.recognizer import EndpointOnly, Recognizer, first_utterance
from hmi.audio import PcmSource, read_wav
from lab import speechgen

# The frozen held-out set's espeak-ng variants and languages, never drawn; its other
# voices are shifted beyond PITCH_LIMIT.
_HELD_OUT_ESPEAK = [i.voice.name.split("+") for i in speechgen.held_out_set().finish
                    if i.voice.engine == "espeak"]
HELD_OUT_VARIANTS = {parts[1] for parts in _HELD_OUT_ESPEAK if len(parts) > 1}
HELD_OUT_LANGUAGES = {parts[0] for parts in _HELD_OUT_ESPEAK}
PITCH_LIMIT = 400  # cents, either way
ACCENTS = tuple(a for a in ("en-us", "en-gb", "en-gb-scotland", "en-gb-x-rp", "en-029",
                            "en-us-nyc", "en-gb-x-gbclan", "en-gb-x-gbcwmd")
                if a not in HELD_OUT_LANGUAGES)
FOREIGN = tuple(f for f in ("de", "fr", "es", "it", "nl", "pl", "sv", "pt", "hi", "ru")
                if f not in HELD_OUT_LANGUAGES)
VARIANTS = tuple(v for v in (
    "Andrea Andy Annie Demonic Denis Diogo Gene Gene2 Henrique Jacky Marco Mario Michael "
    "Mike Nguyen Storm Tweaky adam antonio aunty belinda benjamin boris caleb david ed "
    "edward edward2 f1 f2 f3 f4 f5 grandma grandpa gustave iven iven2 iven3 iven4 john "
    "kaukovalta klatt klatt2 klatt3 klatt4 linda m2 m3 m4 m5 m6 m7 m8 marcelo max michel "
    "miguel norbert pablo paul pedro quincy rob robert sandro shelby steph steph2 steph3 "
    "travis victor zac Alex anika m1 Lee Alicia Hugo").split() if v not in HELD_OUT_VARIANTS)
RECIPE = 2  # the version of the data recipe below: a cache of another is not reused
PASS = 1  # the version of the decoder's verdicts (`tuning_pass`): raise it when they change
FINISH = ("finish", "finish.")
YES = ("yes", "yes.")  # the answer to "did you say finish?" that settles it
NO = ("no", "no.")
# Negatives: the cohort and rhymes (set v6's among them: "thinnish" differs from "finish"
# in one weak fricative), "finish" with more, other short answers, and words a "yes" may
# be taken for. None of set v8's distractors but finished and finishing.
HARD = ("finished", "finishing", "finishes", "finisher", "finished?", "unfinished",
        "refinish", "punish", "punished", "spanish", "danish", "banish", "vanish", "vanished",
        "furnish", "furnished", "perish", "parish", "polish", "relish", "radish", "lavish",
        "famished", "abolish", "brandish", "blemish", "cherish", "fetish", "skirmish",
        "british", "english", "foolish", "selfish", "skittish", "childish", "swedish",
        "impish", "peevish", "spinach", "finesse", "fission", "flourish", "phoenix",
        "fishing", "fish", "finland", "fin", "fitness", "finalist", "diminish",
        "mannish", "varnish", "tarnish", "garnish", "ravish", "feverish", "thinnish", "thin",
        "thinner", "thinking", "vanishing", "finishing touch")
PHRASES_WITH = ("are you finished", "finish soon", "finish later", "finish it",
                "finish it tomorrow", "i'm finished", "is it finished", "did you finish",
                "we finish at five", "don't finish yet", "finish line", "finish the box",
                "i will finish it later", "please finish the job", "finish first",
                "finished already", "not finished yet", "finish it now")
OTHER = ("not yet", "repeat", "help", "problem", "i cannot", "okay", "done", "wait", "fine",
         "finally", "fifty", "fifteen", "fiction", "vision", "mission")
YES_LIKE = ("yet", "less", "guess", "mess", "this", "use", "chess", "yell", "yellow", "ask",
            "test", "just", "s", "bless", "address")


def label(text: str) -> int:
    """The training class (`detector.CLASSES`): 0 "finish" alone, 1 "finish" with more
    sound (finished, finishing, "finish it"), 2 anything else, 3 "yes", 4 "no"."""
    if text in FINISH:
        return FINISH_CLASS
    if text in YES:
        return YES_CLASS
    if text in NO:
        return NO_CLASS
    return 1 if "finish" in text else 2


def voices(rng: random.Random, n: int) -> list[speechgen.Voice]:
    """`n` training voices drawn with `rng`."""
    out = []
    for _ in range(n):
        kind = rng.random()
        pitch = rng.choice((0, 0, *range(-PITCH_LIMIT, PITCH_LIMIT + 1, 50)))
        if kind < 0.62:
            out.append(speechgen.Voice("espeak", f"{rng.choice(ACCENTS)}+{rng.choice(VARIANTS)}",
                                       rng.randrange(110, 235, 5), pitch))
        elif kind < 0.72:
            out.append(speechgen.Voice("espeak", f"{rng.choice(FOREIGN)}+{rng.choice(VARIANTS)}",
                                       rng.randrange(120, 200, 5), pitch))
        elif kind < 0.9:
            out.append(speechgen.Voice("flite", rng.choice(("kal", "kal16", "rms", "slt", "awb")),
                                       round(rng.uniform(0.8, 1.35), 2), pitch))
        else:
            name = rng.choice(("kal_diphone", "ked_diphone", "cmu_us_slt_arctic_hts"))
            out.append(speechgen.Voice("festival", name, round(rng.uniform(0.8, 1.3), 2), pitch))
    return out


def noise(samples: int, rng: np.random.Generator) -> np.ndarray:
    """Pink noise plus a mains hum with random harmonics, in random proportion."""
    spectrum = np.fft.rfft(rng.normal(0, 1, samples))
    freqs = np.fft.rfftfreq(samples, 1 / 16000)
    spectrum[1:] /= np.sqrt(freqs[1:] / freqs[1])
    spectrum[0] = 0
    pink = np.fft.irfft(spectrum, samples)
    t = np.arange(samples) / 16000
    base = rng.choice((50.0, 60.0))
    hum = sum(rng.uniform(0, 1) * np.sin(2 * np.pi * k * base * t + rng.uniform(0, 6.3))
              for k in range(1, 6))
    mix = rng.uniform(0.2, 0.8)
    return mix * pink / pink.std() + (1 - mix) * hum / (np.std(hum) + 1e-9)


def channel(signal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Now and then a room and a microphone of their own: a reverberant tail (RT60 0.15-0.6
    s) and a tilt of the spectrum either way, so no synthesizer's channel is the lesson."""
    if rng.random() < 0.3:
        rt60 = rng.uniform(0.15, 0.6)
        t = np.arange(int(rt60 * 16000)) / 16000
        ir = rng.normal(0, 1, t.size) * np.exp(-6.9 * t / rt60)
        ir[0] = 0.0
        wet = fftconvolve(signal, ir)[: signal.size]
        ratio = rng.uniform(3, 15)  # direct to reverberant, dB
        signal = signal + wet * np.std(signal) / (np.std(wet) + 1e-9) / 10 ** (ratio / 20)
    if rng.random() < 0.3:
        a = rng.uniform(0.2, 0.9)
        signal = lfilter([1.0, -a], [1.0], signal) if rng.random() < 0.5 else lfilter(
            [1.0 - a * 0.7], [1.0, -a * 0.7], signal)
    return signal


def mix(speech: np.ndarray, rng: np.random.Generator) -> bytes:
    """One microphone recording of `speech`: lead, tail sound, trailing room, a channel of
    its own, noise."""
    rms = speechgen.speech_rms(speech)
    parts = [np.zeros(int(rng.uniform(0.3, 0.5) * 16000)), speech]
    tail = rng.choice(("none", "none", "breath", "click"))
    if tail != "none":
        parts.append(np.zeros(int(rng.uniform(0.1, 0.25) * 16000)))
        parts.append(speechgen.tail_sound(tail, rms, np.abs(speech).max(), rng))
    parts.append(np.zeros(int(0.7 * 16000)))
    signal = np.concatenate(parts)
    level = speechgen.speech_rms(signal)
    signal = channel(signal, rng)
    signal *= level / max(speechgen.speech_rms(signal), 1e-9)
    if rng.random() < 0.25:
        signal = signal + rng.normal(0, rng.uniform(5, 40), signal.size)
    else:
        n = noise(signal.size, rng)
        signal = signal + n * rms / 10 ** (rng.uniform(6, 30) / 20)
    return np.clip(np.round(signal), -32768, 32767).astype(np.int16).tobytes()


def _render(job: tuple[int, speechgen.Voice, str, int]) -> list[tuple[int, str, np.ndarray]]:
    index, voice, text, copies = job
    recognizer = Recognizer(EndpointOnly())
    try:
        speech = speechgen.speak(text, voice)
    except subprocess.CalledProcessError:  # an engine that cannot say it: skipped
        return []
    rng = np.random.default_rng(zlib.crc32(f"{index}|{text}|{voice.label}".encode()))
    out = []
    for _ in range(copies):
        cut = first_utterance(mix(speech, rng), recognizer)
        if cut is not None:
            out.append((index, text, features(cut)))
    return out


def training_data(samples: int, seed: int, cache: Path) -> dict[str, np.ndarray]:
    """Features, labels and voice ids of about `samples` utterances (cached per seed)."""
    path = cache / f"finish-detector-data-{RECIPE}-{samples}-{seed}.npz"
    if path.exists():
        with np.load(path) as data:
            return dict(data)
    rng = random.Random(seed)
    pool = voices(rng, max(1, samples // 17))
    jobs = []
    for i, voice in enumerate(pool):
        # The same voice saying "finish" and "finished": the difference is the lesson.
        jobs += [(i, voice, rng.choice(FINISH), 2) for _ in range(2)]
        jobs += [(i, voice, "finished", 2), (i, voice, "finishing", 1)]
        jobs += [(i, voice, w, 1) for w in rng.sample(HARD[2:], 4)]
        jobs += [(i, voice, w, 1) for w in rng.sample(PHRASES_WITH + OTHER + YES_LIKE, 2)]
        jobs += [(i, voice, rng.choice(YES), 2), (i, voice, rng.choice(NO), 1)]
    rows: list[tuple[int, str, np.ndarray]] = []
    t0 = time.perf_counter()
    with multiprocessing.Pool() as workers:
        for n, part in enumerate(workers.imap_unordered(_render, jobs, chunksize=8), 1):
            rows += part
            if n % 200 == 0:
                print(f"  audio: {n}/{len(jobs)} ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
    data = {"x": np.stack([r[2] for r in rows]).astype(np.float16),
            "y": np.array([label(r[1]) for r in rows], dtype=np.int8),
            "voice": np.array([r[0] for r in rows]),
            "text": np.array([r[1] for r in rows])}
    cache.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    return data


class _Watched(FinishDetector):
    """A detector that takes nothing and keeps what it was asked about: the decoder's own
    question, on the decoder's own audio."""

    def __init__(self) -> None:
        super().__init__({}, float("inf"))
        self.asked: bytes | None = None

    def score(self, pcm: bytes) -> float:
        self.asked = pcm
        return 0.0

    def yes_score(self, pcm: bytes) -> float:
        return self.score(pcm)


@dataclass
class Calibration:
    """The tuning corpora as the decoder hands them to the detector: features of the
    "finish" trials and of the yeses that answer a finish trial's question where the
    decoder asks the detector, of every distractor and every no that answers a
    distractor's question as the decoder heard it;
    how many trials in all, and how many finishes and yeses the decoder verified alone."""

    finish: np.ndarray
    other: np.ndarray
    yes: np.ndarray
    no: np.ndarray
    finish_items: int
    other_items: int
    finish_verified: int
    yes_verified: int


_WATCHED: tuple[Recognizer, _Watched] | None = None  # one per calibration process


@dataclass
class Heard:
    """One tuning utterance as the decoder heard it: its kind ("finish" trial, "other"
    distractor, "yes" or "no" answer), its item, whether the decoder verified it alone, and
    the audio it handed to the detector (of a negative, what the decoder heard, asked or
    not; None: nothing to hand over)."""

    kind: str
    item: speechgen.Item
    verified: bool
    pcm: bytes | None


def _asked(job: tuple[str, speechgen.Item, Path]) -> Heard:
    """One tuning utterance through the real recognizer (asked "did you say finish?" first
    if it is an answer): whether the decoder verified it alone, and what it handed to the
    detector; of a negative (a distractor, a "no"), what the decoder heard, whether it asked
    the detector or not."""
    from hmi.asr.pocketsphinx_decoder import ANSWERS, AWAITED, PocketsphinxDecoder

    global _WATCHED
    if _WATCHED is None:
        watched = _Watched()
        _WATCHED = Recognizer(PocketsphinxDecoder(detector=watched)), watched
    recognizer, detector = _WATCHED
    kind, item, audio = job
    answer = kind in ("yes", "no")
    detector.asked = None
    recognizer.new_stream()
    heard = recognizer.listen(PcmSource(read_wav(item.render(audio))).chunks(),
                              expect=ANSWERS | {AWAITED} if answer else frozenset())
    if heard is None:  # nothing heard: nothing to hand over
        return Heard(kind, item, False, None)
    verified = heard.command == ("yes" if answer else AWAITED)
    if kind in ("other", "no"):
        return Heard(kind, item, verified, detector.asked or recognizer.last_utterance)
    taken = detector.asked is not None and (answer or heard.candidate == AWAITED)
    return Heard(kind, item, verified, detector.asked if taken else None)


def tuning_pass(audio: Path, cache: Path | None = None) -> list[Heard]:
    """The tuning corpora (`speechgen.tuning_sets`: the test set and the earlier held-out
    sets) through the real recognizer, each trial's answer too (its voice under its
    condition with a fresh seed, as the benchmark's worker answers). Cached in `cache`
    under a key of the tuning manifests and PASS, so new tuning data makes a new pass."""
    finish, other = speechgen.tuning_sets()
    key = zlib.crc32(b"".join(m.read_bytes() for m in speechgen.EARLIER_MANIFESTS.values()))
    path = cache / f"tuning-pass-{PASS}-{key:08x}.pickle" if cache else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    offset = speechgen.ANSWER_SEED_OFFSET
    jobs = [*(("finish", i, audio) for i in finish), *(("other", i, audio) for i in other),
            *(("yes", i.answer("yes", offset), audio) for i in finish),
            *(("no", i.answer("no", offset), audio) for i in other)]
    out: list[Heard] = []
    t0 = time.perf_counter()
    with multiprocessing.Pool() as workers:
        for n, heard in enumerate(workers.imap(_asked, jobs, chunksize=8), 1):
            out.append(heard)
            if n % 400 == 0:
                print(f"  tuning pass: {n}/{len(jobs)} ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(out))
    return out


def calibration(audio: Path, cache: Path | None = None) -> Calibration:
    """What the decoder would hand to the detector on the tuning corpora (`tuning_pass`: a
    "finish" candidate of at most DETECT_WORDS pass-1 words, an answer it left in doubt),
    and every negative as the decoder heard it, as features."""
    heard = tuning_pass(audio, cache)
    asked: dict[str, list[np.ndarray]] = {k: [] for k in ("finish", "other", "yes", "no")}
    verified = {"finish": 0, "yes": 0}
    for h in heard:
        if h.verified and h.kind in verified:
            verified[h.kind] += 1
        elif h.pcm is not None:
            asked[h.kind].append(features(h.pcm))
    empty = np.zeros((0, MELS, FRAMES), np.float32)
    arrays = {k: np.array(v) if v else empty for k, v in asked.items()}
    return Calibration(**arrays, finish_items=sum(h.kind == "finish" for h in heard),
                       other_items=sum(h.kind == "other" for h in heard),
                       finish_verified=verified["finish"], yes_verified=verified["yes"])


def train(data: dict[str, np.ndarray], epochs: int, seed: int) -> tuple[dict, float]:
    """One network of `hmi.asr.detector`, trained in torch (`seed`: its start, order and
    validation voices); the weights of its best epoch and their validation loss."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    voice_ids = np.unique(data["voice"])
    held = set(np.random.default_rng(seed).choice(voice_ids, max(1, len(voice_ids) * 15 // 100),
                                                  replace=False))
    val = np.isin(data["voice"], list(held))
    x = torch.tensor(data["x"].astype(np.float32))[:, None]
    y = torch.tensor(data["y"].astype(np.int64))

    def block(c_in: int, c_out: int) -> list[nn.Module]:
        return [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]

    convs = nn.Sequential(*block(1, 16), *block(16, 32), *block(32, 32))
    head = nn.Sequential(nn.Flatten(), nn.Dropout(0.3), nn.Linear(32 * 20, 64), nn.ReLU(),
                         nn.Linear(64, CLASSES))

    def forward(batch: torch.Tensor) -> torch.Tensor:
        return head(convs(batch).mean(2))

    params = [*convs.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=2e-3, weight_decay=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    loss_fn = nn.CrossEntropyLoss()
    tr = np.flatnonzero(~val)
    best, best_state = float("inf"), None
    for epoch in range(epochs):
        convs.train(), head.train()
        order = np.random.default_rng(seed + epoch).permutation(tr)
        for start in range(0, len(order), 64):
            idx = torch.tensor(order[start : start + 64])
            batch = x[idx]
            # Time shifts of up to 80 ms: the endpointer's cut moves with the noise.
            shift = int(np.random.default_rng(seed * 1000 + start).integers(-8, 9))
            batch = torch.roll(batch, shift, dims=3)
            # A few mel bands masked: no voice is heard the same in every band.
            band = int(np.random.default_rng(seed * 7 + start).integers(0, MELS - 4))
            if start % 128 == 0:
                batch = batch.clone()
                batch[:, :, band : band + 4] = 0.0
            opt.zero_grad()
            loss = loss_fn(forward(batch), y[idx])
            loss.backward()
            opt.step()
        schedule.step()
        convs.eval(), head.eval()
        with torch.no_grad():
            v = loss_fn(forward(x[val]), y[val]).item()
        print(f"  epoch {epoch + 1}/{epochs}: validation loss {v:.4f}", file=sys.stderr)
        if v < best:
            best = v
            best_state = {f"conv{i}.{k}": t.detach().numpy().copy()
                          for i, layer in enumerate(m for m in convs if isinstance(m, nn.Conv2d))
                          for k, t in (("w", layer.weight), ("b", layer.bias))}
            dense = [m for m in head if isinstance(m, nn.Linear)]
            best_state.update({f"fc{i}.{k}": t.detach().numpy().copy()
                               for i, layer in enumerate(dense)
                               for k, t in (("w", layer.weight), ("b", layer.bias))})
    return best_state, best


def write_weights(weights: dict[str, np.ndarray], out: Path, margin: float, audio: Path,
                  cache: Path | None = None) -> dict:
    """Calibrate on the tuning corpora, keep the networks that take the most tuning
    "finish" trials in one turn (each alone, or all averaged), and write them to `out` with
    their thresholds; the calibration's figures. The yes threshold sits over every
    tuning utterance that is not a yes (the noes, and the trials themselves)."""
    data = calibration(audio, cache)
    models = sorted({k.split(".", 1)[0] for k in weights})
    choices = [[m] for m in models] + ([models] if len(models) > 1 else [])
    not_yes = np.concatenate([data.no, data.finish, data.other])
    best: dict = {}
    for chosen in choices:
        kept = {k: v for k, v in weights.items() if k.split(".", 1)[0] in chosen}
        detector = FinishDetector(kept, 1.0)
        other = detector.scores(data.other)
        threshold = float(other.max()) + margin if other.size else 0.5
        taken = data.finish_verified + int(np.sum(detector.scores(data.finish) >= threshold))
        one_turn = taken / max(1, data.finish_items)
        negatives = detector.scores(not_yes, YES_CLASS)
        yes_threshold = float(negatives.max()) + margin if negatives.size else 0.5
        yeses = data.yes_verified + int(np.sum(detector.scores(data.yes, YES_CLASS)
                                               >= yes_threshold))
        yes_rate = yeses / max(1, data.finish_items)
        print(f"  networks {'+'.join(chosen)}: threshold {threshold:.4f}, tuning finish in "
              f"one turn {one_turn:.3f}; yes threshold {yes_threshold:.4f}, tuning yes "
              f"{yes_rate:.3f} (decoder alone {data.yes_verified / max(1, data.finish_items):.3f})",
              file=sys.stderr)
        if not best or (one_turn, yes_rate) > (best["tuning_finish_one_turn"],
                                               best["tuning_yes"]):
            best = {"networks": chosen, "threshold": threshold,
                    "tuning_finish_one_turn": one_turn, "yes_threshold": yes_threshold,
                    "tuning_yes": yes_rate, "weights": kept,
                    "highest_distractor": float(other.max()) if other.size else None}
    np.savez_compressed(out, threshold=np.float32(best["threshold"]),
                        yes_threshold=np.float32(best["yes_threshold"]), **best.pop("weights"))
    return {**best, "tuning_finish": data.finish_items, "tuning_distractors": data.other_items,
            "distractors_scored": int(len(data.other)), "noes_scored": int(len(data.no)),
            "tuning_yes_decoder_alone": data.yes_verified / max(1, data.finish_items),
            "weights": str(out)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=34000, help="about this many utterances")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--models", type=int, default=2, help="networks to average")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--margin", type=float, default=0.01,
                        help="added to the highest negative score to make the threshold")
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "shopfloor")
    parser.add_argument("--out", type=Path, default=WEIGHTS)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--recalibrate", action="store_true",
                        help="keep the networks in --out, set only their thresholds anew")
    args = parser.parse_args(argv)
    audio = args.cache / "finish-detector-audio"
    if args.recalibrate:
        with np.load(args.out) as stored:
            weights = {k: stored[k] for k in stored.files if "." in k}  # not the thresholds
        summary = write_weights(weights, args.out, args.margin, audio, args.cache)
    else:
        data = training_data(args.samples, args.seed, args.cache)
        print(f"  {len(data['y'])} utterances, {int((data['y'] == 0).sum())} of them finish",
              file=sys.stderr)
        weights, losses = {}, []
        for k in range(args.models):
            state, loss = train(data, args.epochs, args.seed + k)
            weights.update({f"m{k}.{name}": v.astype(np.float16) for name, v in state.items()})
            losses.append(loss)
        summary = {"utterances": int(len(data["y"])), "validation_loss": losses,
                   **write_weights(weights, args.out, args.margin, audio, args.cache)}
    print(json.dumps(summary, indent=1) if args.json else
          "\n".join(f"{k:>24}: {v}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
