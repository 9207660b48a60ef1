"""Per-worker enrolment: a few samples of each command in the worker's own voice, and a
speaker-dependent template check on top of the recognizer.

The general recognizer knows no one's voice, and in machine noise it asks back about every
"finish", even one that passed all its checks, because there its cohort check is not safe
alone. Enrolled samples are a second, independent check for this worker: such a candidate
is compared (dynamic time warping over cepstra) with the worker's own samples of every
enrolled command, and taken only when the nearest samples are of that very command, within
the worker's own spread of it (times `slack`), and clearly nearer than any other command's
(`margin`). The profile never lifts any other doubt (a sound after the word, a rival word
winning) and never turns other speech into a command.

The profile also keeps the word embeddings (`hmi.asr.embedding`, a model trained on real
speech) of the worker's samples of EMBEDDED commands. With the learned detector on, a
"finish" candidate the decoder hands to the detector is then scored by the enrolled fusion
(`hmi.asr.fusion`): the detector's score together with the candidate's cosine to the
worker's own "finish" samples.

A profile is a small `.npz` file per worker (`profile_path`), written by `shopfloor enroll`.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.fft import dct

from hmi.audio import SAMPLE_RATE
from runtime.errors import ShopfloorError

PROFILE_DIR_ENV = "SHOPFLOOR_VOICE_PROFILES"
N_MEL, N_CEPS = 26, 13
HOP = 320  # 20 ms: a coarser step than the decoders', enough for templates, 4x less DTW
SPEECH_DB = 30.0  # frames within this of the loudest are the speech
EMBEDDED = ("finish", "yes", "no")  # commands whose samples' word embeddings are kept


@dataclass
class VoiceProfile:
    """One worker's enrolled commands: cepstral templates and the per-command acceptance
    distance learned from how far the worker's samples of it are from one another."""

    worker: str
    templates: dict[str, list[np.ndarray]]
    limits: dict[str, float]
    # Set on the tuning corpus: cepstral DTW puts a worker's "finished" as near their
    # "finish" samples as a true "finish" (both about 0.3 of the samples' own spread), so
    # only a clear margin over the other enrolled commands is safe, and rarely reached.
    slack: float = 0.5
    margin: float = 0.55
    # Unit word embeddings (samples x DIMENSIONS) of EMBEDDED commands; empty in a profile
    # written before they were kept (then the fusion is not used).
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)

    def confirms(self, command: str, pcm: bytes) -> bool:
        """Whether `pcm` matches this worker's samples of `command` and no other command."""
        if command not in self.templates:
            return False
        query = features(pcm)
        if query.shape[0] < 5:
            return False
        nearest = {c: min(dtw(query, t) for t in ts) for c, ts in self.templates.items()}
        own = nearest.pop(command)
        rival = min(nearest.values(), default=np.inf)
        return own <= self.limits[command] * self.slack and own <= self.margin * rival

    def similarity(self, command: str, pcm: bytes) -> float | None:
        """The highest cosine of the utterance `pcm` (the endpointer's cut) to this
        worker's samples of `command`; None when none of them were embedded."""
        samples = self.embeddings.get(command)
        if samples is None or not len(samples):
            return None
        from hmi.asr.embedding import load_embedder

        return float(np.max(samples @ load_embedder().embed(pcm)))

    def save(self, path: Path) -> Path:
        """Write the profile (atomically, so a reader never sees half of one)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f"{c}__{i}": t for c, ts in self.templates.items() for i, t in enumerate(ts)}
        arrays["__limits__"] = np.array([self.limits[c] for c in sorted(self.limits)])
        arrays["__commands__"] = np.array(sorted(self.limits))
        arrays.update({f"__embedding__{c}": e for c, e in self.embeddings.items()})
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path, worker: str) -> VoiceProfile:
        """Read a profile written by `save`; a clear error if it is missing or damaged."""
        try:
            with np.load(path) as data:
                commands = [str(c) for c in data["__commands__"]]
                limits = dict(zip(commands, map(float, data["__limits__"])))
                templates: dict[str, list[np.ndarray]] = {}
                embeddings: dict[str, np.ndarray] = {}
                for key in data.files:
                    if key.startswith("__embedding__"):
                        embeddings[key.removeprefix("__embedding__")] = data[key]
                    elif not key.startswith("__"):
                        templates.setdefault(key.rsplit("__", 1)[0], []).append(data[key])
        except (OSError, KeyError, ValueError) as err:
            raise ShopfloorError(f"voice profile {path} cannot be read: {err}") from err
        return cls(worker, templates, limits, embeddings=embeddings)


def enrol(worker: str, samples: Mapping[str, Sequence[bytes]]) -> VoiceProfile:
    """Build a worker's profile from PCM samples per command (at least two of each, so
    that the samples can say how much the worker's own rendition varies): recordings or
    the endpointer's cuts of them, either. The word embeddings are of each sample as the
    endpointer cuts it, the audio the decoder hands the detector."""
    templates = {c: [features(_cleaned(p)) for p in pcms] for c, pcms in samples.items()}
    limits = {}
    for command, ts in templates.items():
        ts = [t for t in ts if t.shape[0] >= 5]
        if len(ts) < 2:
            raise ShopfloorError(f"enrolment of {worker}: {command!r} needs at least two "
                                 "samples with speech in them")
        templates[command] = ts
        # How far each sample is from the nearest other one: the worker's own spread.
        limits[command] = max(min(dtw(a, b) for j, b in enumerate(ts) if j != i)
                              for i, a in enumerate(ts))
    return VoiceProfile(worker, templates, limits, embeddings=_embeddings(samples))


def _embeddings(samples: Mapping[str, Sequence[bytes]]) -> dict[str, np.ndarray]:
    """The word embeddings of the samples of EMBEDDED commands, each cut as the decoder
    gets it (a sample without speech in it has none)."""
    from hmi.asr.embedding import load_embedder
    from hmi.asr.recognizer import EndpointOnly, Recognizer, first_utterance

    embedder, cutter = load_embedder(), Recognizer(EndpointOnly())
    out = {}
    for command in EMBEDDED:
        cuts = [c for c in (first_utterance(p, cutter) for p in samples.get(command, ()))
                if c is not None]
        if cuts:
            out[command] = np.stack([embedder.embed(c) for c in cuts])
    return out


def _cleaned(pcm: bytes) -> bytes:
    """A sample as the recognizer hears it: through the same front end."""
    from hmi.asr.frontend import NoiseSuppressor

    return NoiseSuppressor().process(pcm)


def profile_path(worker: str, directory: str | Path | None = None) -> Path:
    """Where a worker's profile lives: `directory`, `SHOPFLOOR_VOICE_PROFILES`, or
    ~/.local/share/shopfloor/voices."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", worker):
        raise ShopfloorError(f"worker name {worker!r}: use letters, digits, '_', '.' or '-'")
    base = directory or os.environ.get(PROFILE_DIR_ENV) or (
        Path.home() / ".local" / "share" / "shopfloor" / "voices")
    return Path(base) / f"{worker}.npz"


def features(pcm: bytes) -> np.ndarray:
    """Mean-normalised cepstra (13 per 20 ms frame) of the speech part of `pcm`: the frames
    within 30 dB of the loudest, so leading and trailing noise do not count."""
    x = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    if x.size < 400:
        return np.zeros((0, N_CEPS))
    raw = np.lib.stride_tricks.sliding_window_view(x, 400)[::HOP]
    energy = 10 * np.log10((raw**2).sum(1) + 1e-9)  # before pre-emphasis lifts the hiss
    keep = np.flatnonzero(energy > energy.max() - SPEECH_DB)
    emphasized = np.append(x[0], x[1:] - 0.97 * x[:-1])
    frames = np.lib.stride_tricks.sliding_window_view(emphasized, 400)[::HOP]
    frames = frames[keep[0] : keep[-1] + 1] * np.hamming(400)
    power = np.abs(np.fft.rfft(frames, 512)) ** 2
    ceps = dct(np.log(power @ _mel_bank().T + 1e-9), type=2, norm="ortho", axis=1)[:, 1:N_CEPS + 1]
    return ceps - ceps.mean(0)


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Dynamic time warping distance of two cepstral sequences, per step of the path;
    computed one anti-diagonal at a time, so it costs numpy calls, not Python loops."""
    n, m = len(a), len(b)
    cost = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for d in range(2, n + m + 1):  # i + j == d, with 1 <= i <= n and 1 <= j <= m
        i = np.arange(max(1, d - m), min(n, d - 1) + 1)
        j = d - i
        best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
        acc[i, j] = cost[i - 1, j - 1] + best
    return float(acc[n, m] / (n + m))


@functools.cache
def _mel_bank() -> np.ndarray:
    """Triangular mel filters over 64 Hz-8 kHz for a 512-point FFT (computed once)."""
    top = 2595 * np.log10(1 + (SAMPLE_RATE / 2) / 700)
    low = 2595 * np.log10(1 + 64 / 700)
    edges = 700 * (10 ** (np.linspace(low, top, N_MEL + 2) / 2595) - 1)
    bins = np.floor(513 * edges / SAMPLE_RATE).astype(int)
    bank = np.zeros((N_MEL, 257))
    for k in range(N_MEL):
        lo, mid, hi = bins[k], bins[k + 1], bins[k + 2]
        bank[k, lo:mid] = (np.arange(lo, mid) - lo) / max(1, mid - lo)
        bank[k, mid:hi] = (hi - np.arange(mid, hi)) / max(1, hi - mid)
    return bank
