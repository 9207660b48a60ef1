"""The vosk (Kaldi) backend: production recognition with a downloaded model, whose
directory comes from configuration or `SHOPFLOOR_VOSK_MODEL`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import vosk

from hmi.asr import COMMAND_WORDS, PHRASES, VOSK_MODEL_ENV
from hmi.audio import SAMPLE_RATE
from runtime.errors import ShopfloorError


class VoskDecoder:
    """vosk (Kaldi) restricted to the command words, with `[unk]` catching everything else,
    so out-of-grammar speech comes back as unknown instead of the nearest command."""

    def __init__(self, model_path: str | Path | None = None) -> None:
        path = resolve_vosk_model(model_path)
        vosk.SetLogLevel(-1)
        try:
            self._model = vosk.Model(str(path))
        except Exception as err:  # vosk raises a bare Exception on a bad model directory
            raise ShopfloorError(f"vosk could not load the model at {path}: {err}") from err
        words = sorted(COMMAND_WORDS)
        self._grammar = json.dumps(sorted(PHRASES) + words + ["[unk]"])
        self._rec = None

    def start(self) -> None:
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
