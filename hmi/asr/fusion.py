"""The enrolled fusion: for a worker enrolled with `shopfloor enroll`, a "finish" candidate
the decoder hands to the learned detector is scored by two independent scores together,
the detector's (trained on synthetic voices, speaker independent) and the word embedding's
cosine to the worker's own "finish" samples (`hmi.asr.embedding`, trained on real speech).

The two are on different scales, so each is ranked against the tuning data's negatives
(every distractor as the decoder heard it, with its own voice enrolled): the fused score
is the sum of the two ranks, the fraction of negatives at or under each score (a
rank-sum, 0 to 2). A candidate is taken at or over `threshold`, which
`tools/calibrate_enrolled_fusion.py` sets over every tuning negative's fused score; it
ships beside the networks as `enrolled_fusion.npz`. `detector_alone` says whether the
detector still takes a candidate alone, at `detector_threshold` (set anew over every
tuning distractor); the calibration keeps what took more tuning trials in one turn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.errors import ShopfloorError

FUSION = Path(__file__).with_name("enrolled_fusion.npz")


class EnrolledFusion:
    """`score(detector, cosine)`: the rank-sum of the two scores against the tuning
    negatives' (`detector_negatives`, `cosine_negatives`); taken at or over `threshold`,
    or with `detector_alone` by a detector score at or over `detector_threshold`."""

    def __init__(self, detector_negatives: np.ndarray, cosine_negatives: np.ndarray,
                 threshold: float, detector_alone: bool = False,
                 detector_threshold: float = float("inf")) -> None:
        self._detector = np.sort(np.asarray(detector_negatives, np.float64))
        self._cosine = np.sort(np.asarray(cosine_negatives, np.float64))
        self.threshold, self.detector_alone = threshold, detector_alone
        self.detector_threshold = detector_threshold

    def score(self, detector: float, cosine: float) -> float:
        return float(_rank(self._detector, detector) + _rank(self._cosine, cosine))

    def scores(self, detector: np.ndarray, cosine: np.ndarray) -> np.ndarray:
        return _rank(self._detector, detector) + _rank(self._cosine, cosine)

    def save(self, path: Path) -> Path:
        np.savez_compressed(path, detector_negatives=self._detector.astype(np.float32),
                            cosine_negatives=self._cosine.astype(np.float32),
                            threshold=np.float64(self.threshold),
                            detector_alone=np.bool_(self.detector_alone),
                            detector_threshold=np.float64(self.detector_threshold))
        return path


def _rank(negatives: np.ndarray, x: float | np.ndarray) -> np.ndarray:
    """The fraction of `negatives` (sorted) at or under `x`."""
    return np.searchsorted(negatives, x, side="right") / max(1, negatives.size)


def load_fusion(path: Path = FUSION) -> EnrolledFusion:
    """The fusion stored in `path`; a clear error naming the file if it cannot be read."""
    try:
        with np.load(path) as data:
            return EnrolledFusion(data["detector_negatives"], data["cosine_negatives"],
                                  float(data["threshold"]), bool(data["detector_alone"]),
                                  float(data["detector_threshold"]))
    except (OSError, ValueError, KeyError) as err:
        raise ShopfloorError(f"{path}: cannot read the enrolled fusion: {err}") from err
