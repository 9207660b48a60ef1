"""A learned check of "finish": a small convolutional network over the utterance's log-mel
spectrogram that says whether the utterance is the word "finish" and nothing else, and
whether the answer to "did you say finish?" is "yes".

pocketsphinx's en-us model scores "finish" against "finished", "punish" or "vanished" with
margins that overlap in factory noise, so on its own the decoder asks back about nearly
every "finish" it hears in noise. The detector is trained (`tools/train_finish_detector.py`)
on synthetic voices under noise of its own, with those words as the negatives, and only
ever *adds* a way to take a "finish" in one turn: the decoder still decides what is a
finish-like utterance at all, and a low score leaves the question the HMI asks back. The
same network hears that question's answer: a "yes" the decoder's own checks left in doubt
("yes" with its /s/ lost in noise, "use", "what") may be taken when it scores over a
threshold of its own; it never turns a verified "no" into a yes.

Inference is plain numpy (no torch at run time): three 3x3 convolutions with ReLU and 2x2
max pooling, a mean over frequency, then two dense layers over the time map, so the
network sees where the speech is as well as what it is ("finish it now" is not
"finish"). The score is the mean over a few networks trained from different seeds and
over the window shifted by SHIFTS frames: one network's blind spot for a voice it never
heard is rarely another's. The weights ship with the package (`finish_detector.npz`,
float16).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import numpy as np

from hmi.audio import SAMPLE_RATE
from runtime.errors import ShopfloorError

WEIGHTS = Path(__file__).with_name("finish_detector.npz")
MELS = 40
# 1.6 s from the start of the endpointer's cut (0.25 s before its speech onset): "finish"
# and what may follow it. The cut is the alignment; the decoder gets the same audio.
FRAMES = 160
HOP = SAMPLE_RATE // 100  # 10 ms
WINDOW = 400  # 25 ms
FLOOR_DB = 50.0  # the spectrogram is in dB under its loudest bin, clipped here
SHIFTS = (-3, 0, 3)  # frames; the endpointer's cut moves by about that much with the noise
# The network's classes: "finish" alone, "finish" with more (finished, finishing, "finish
# it"), anything else, "yes", "no". Telling the first two apart is most of its job.
CLASSES = 5
FINISH_CLASS, YES_CLASS, NO_CLASS = 0, 3, 4


def features(pcm: bytes) -> np.ndarray:
    """The network's input for an utterance (16 kHz int16): MELS x FRAMES log-mel energies
    scaled to [0, 1] under the utterance's own loudest bin, so that the level of voice and
    microphone does not matter."""
    x = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    if x.size < WINDOW:
        x = np.pad(x, (0, WINDOW - x.size))
    frames = np.lib.stride_tricks.sliding_window_view(x, WINDOW)[::HOP]
    power = np.abs(np.fft.rfft(frames * np.hamming(WINDOW), n=512, axis=1)) ** 2
    mel = 10 * np.log10(power @ _mel_bank().T + 1.0)
    mel = np.clip(mel - mel.max() + FLOOR_DB, 0.0, FLOOR_DB)[:FRAMES] / FLOOR_DB
    out = np.zeros((FRAMES, MELS))
    out[: len(mel)] = mel
    return out.T.astype(np.float32)


@lru_cache(maxsize=1)
def _mel_bank() -> np.ndarray:
    """Triangular mel filters, 64 Hz to 7.8 kHz, over a 512-point FFT."""
    def mel(f: np.ndarray) -> np.ndarray:
        return 2595 * np.log10(1 + f / 700)

    edges = 700 * (10 ** (np.linspace(mel(np.array(64.0)), mel(np.array(7800.0)), MELS + 2)
                          / 2595) - 1)
    freqs = np.fft.rfftfreq(512, 1 / SAMPLE_RATE)
    bank = np.zeros((MELS, freqs.size))
    for i in range(MELS):
        lo, mid, hi = edges[i : i + 3]
        bank[i] = np.clip(np.minimum((freqs - lo) / (mid - lo), (hi - freqs) / (hi - mid)), 0, None)
    return bank


class FinishDetector:
    """The trained networks (`weights`: arrays named "m0.conv0.w" ... one prefix per
    network): `score(pcm)` is their probability that the utterance is "finish" alone,
    `yes_score(pcm)` that it is "yes". Accepting takes a score at or over `threshold`
    (finish) or `yes_threshold`, which are stored with the weights, chosen at training time
    above every negative of the calibration data. `load_detector` reads the shipped file."""

    def __init__(self, weights: Mapping[str, np.ndarray], threshold: float,
                 yes_threshold: float = float("inf")) -> None:
        self.threshold, self.yes_threshold = threshold, yes_threshold
        prefixes = sorted({k.split(".", 1)[0] for k in weights})
        self._models = [{k.split(".", 1)[1]: v.astype(np.float32) for k, v in weights.items()
                         if k.startswith(f"{p}.")} for p in prefixes]

    def score(self, pcm: bytes) -> float:
        return float(self.scores(features(pcm)[None])[0])

    def yes_score(self, pcm: bytes) -> float:
        return float(self.scores(features(pcm)[None], YES_CLASS)[0])

    def scores(self, batch: np.ndarray, cls: int = FINISH_CLASS) -> np.ndarray:
        """Probabilities of class `cls` for a batch of `features` (N x MELS x FRAMES): the
        mean over the networks and the SHIFTS."""
        if not len(batch):
            return np.zeros(0)
        shifted = np.concatenate([np.roll(batch, s, axis=2) for s in SHIFTS])
        p = np.mean([_probability(w, shifted)[:, cls] for w in self._models], axis=0)
        return p.reshape(len(SHIFTS), len(batch)).mean(0)


def load_detector(path: Path = WEIGHTS) -> FinishDetector:
    """The detector stored in `path` (its weights and thresholds); a clear error naming the
    file if it cannot be read."""
    try:
        with np.load(path) as data:
            weights = {k: data[k] for k in data.files}
        threshold = float(weights.pop("threshold"))
        yes_threshold = float(weights.pop("yes_threshold"))
    except (OSError, ValueError, KeyError) as err:
        raise ShopfloorError(f"{path}: cannot read the finish detector's weights: {err}") from err
    return FinishDetector(weights, threshold, yes_threshold)


def _probability(w: dict[str, np.ndarray], batch: np.ndarray) -> np.ndarray:
    """One network's class probabilities (N x CLASSES) for each item of `batch`."""
    h = batch[:, None]
    for i in range(3):
        h = _pool(np.maximum(_conv(h, w[f"conv{i}.w"], w[f"conv{i}.b"]), 0))
    h = h.mean(2).reshape(len(batch), -1)  # over frequency: channels x time
    h = np.maximum(h @ w["fc0.w"].T + w["fc0.b"], 0)
    logits = h @ w["fc1.w"].T + w["fc1.b"]
    odds = np.exp(logits - logits.max(1, keepdims=True))
    return odds / odds.sum(1, keepdims=True)


def _conv(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 convolution with padding 1 (N x C x H x W -> N x K x H x W), as im2col."""
    n, c, hgt, wid = x.shape
    p = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)))
    cols = np.lib.stride_tricks.sliding_window_view(p, (3, 3), axis=(2, 3))  # N C H W 3 3
    cols = cols.transpose(0, 2, 3, 1, 4, 5).reshape(n, hgt, wid, c * 9)
    out = cols @ w.reshape(w.shape[0], -1).T + b
    return out.transpose(0, 3, 1, 2)


def _pool(x: np.ndarray) -> np.ndarray:
    """2x2 max pooling (odd edges dropped)."""
    n, c, hgt, wid = x.shape
    x = x[:, :, : hgt // 2 * 2, : wid // 2 * 2]
    return x.reshape(n, c, hgt // 2, 2, wid // 2, 2).max(axis=(3, 5))
