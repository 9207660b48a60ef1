"""A word embedding trained on real speech, for enrolled workers: efficientword-net's
ResNet-50 ArcFace model (PyPI `efficientword-net`, Apache-2.0), trained on MLCommons'
Multilingual Spoken Words (recordings of people from Common Voice), not on synthetic
voices like the learned detector (`hmi.asr.detector`).

It maps 1.5 s of audio to a unit vector of 2,048 dimensions in which recordings of one
word lie close together. An enrolled worker's own samples of "finish", "yes" and "no" are
stored as such vectors in the voice profile (`hmi.asr.enrolment`); a candidate's cosine
to them is one of the two scores the enrolled fusion (`hmi.asr.fusion`) combines.

The quantized (qint8) ONNX model is used: 22 MB, about 11 ms per utterance on one core,
run by the onnxruntime the project already has. The package is installed with `--no-deps`
(deploy/setup.sh): its declared pyaudio, typer and requests are for its own microphone
demo; only its model files and `audio_utils.logfbank` are used here.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path

import numpy as np

from hmi.audio import SAMPLE_RATE
from runtime.errors import ShopfloorError

WINDOW = int(1.5 * SAMPLE_RATE)  # the model's input: 1.5 s from the endpointer's cut
MODEL = "models/resnet_50_arc/slim_93%_accuracy_72.7390%_qint8.onnx"
DIMENSIONS = 2048


def model_path() -> Path:
    """The qint8 model inside the installed package; a clear error if it is not there."""
    spec = importlib.util.find_spec("eff_word_net")
    if spec is None or spec.origin is None:
        raise ShopfloorError("the word embedding needs the efficientword-net package: "
                             "pip install --no-deps efficientword-net (deploy/setup.sh does)")
    path = Path(spec.origin).parent / MODEL
    if not path.is_file():
        raise ShopfloorError(f"efficientword-net is installed but its model {path} is missing")
    return path


class WordEmbedder:
    """`embed(pcm)`: the unit embedding of an utterance (16 kHz int16, the endpointer's
    cut: its first 1.5 s hold the word and what follows it, as the detector's window)."""

    def __init__(self, path: Path | None = None) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        # One thread: the decoder and the HMI share a small machine, and one utterance is
        # too short a job to split.
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        options.log_severity_level = 3
        self._session = ort.InferenceSession(str(path or model_path()), options,
                                             providers=["CPUExecutionProvider"])
        self._input = self._session.get_inputs()[0].name

    def embed(self, pcm: bytes) -> np.ndarray:
        from eff_word_net.audio_utils import logfbank

        x = np.frombuffer(pcm, dtype=np.int16)[:WINDOW].astype(np.float64) / 32768.0
        x = np.pad(x, (0, WINDOW - x.size))
        # The filterbank the model was trained with (its own audio_processing module's).
        bank = logfbank(x, samplerate=SAMPLE_RATE, winlen=0.025, winstep=0.01, nfilt=64,
                        nfft=512, preemph=0.0)
        out = self._session.run(None, {self._input: bank[None, None].astype(np.float32)})[0][0]
        return (out / max(float(np.linalg.norm(out)), 1e-9)).astype(np.float32)


@lru_cache(maxsize=1)
def load_embedder() -> WordEmbedder:
    """The one embedder of this process (the model loads in about half a second)."""
    return WordEmbedder()
