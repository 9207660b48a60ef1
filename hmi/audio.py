"""Audio in and out for the speech HMI: 16 kHz mono 16-bit PCM everywhere.

Recognizers want one format, so every source converts on the way in. Sources are a
microphone (sounddevice/PortAudio), a WAV file, a WAV stream (e.g. stdin) or a directory of
WAVs consumed one per order (headless runs and tests). Sinks take rendered speech: a sound
device, or a directory that keeps every utterance (there is no sound card on CI).
"""

from __future__ import annotations

import io
import shutil
import threading
import wave
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol

import numpy as np
from scipy.signal import resample_poly

from runtime.errors import ShopfloorError

SAMPLE_RATE = 16000
CHUNK_SECONDS = 0.03  # one VAD frame; small enough for low latency


class AudioSource(Protocol):
    """Something that yields 16 kHz mono int16 PCM chunks until it runs out or is closed."""

    def chunks(self) -> Iterator[bytes]:
        """PCM chunks in arrival order."""
        ...

    def close(self) -> None:
        """Stop yielding; safe to call from another thread."""
        ...


class AudioSink(Protocol):
    """Where rendered speech goes: a headset, or a directory when there is no sound card."""

    def play(self, wav: Path) -> None:
        """Play (or keep) one rendered utterance; returns when it has been delivered."""
        ...


def to_pcm16k(samples: np.ndarray, rate: int) -> bytes:
    """Mix to mono and resample to 16 kHz so every recognizer sees one format."""
    data = samples.astype(np.float64)
    if data.ndim == 2:
        data = data.mean(axis=1)
    if rate != SAMPLE_RATE:
        g = np.gcd(rate, SAMPLE_RATE)
        data = resample_poly(data, SAMPLE_RATE // g, rate // g)
    return np.clip(np.round(data), -32768, 32767).astype("<i2").tobytes()


def read_wav(source: str | Path | BinaryIO) -> bytes:
    """Whole WAV (path or binary stream) as 16 kHz mono int16 PCM; clear error if not a WAV."""
    name = str(source) if isinstance(source, str | Path) else "stream"
    try:
        with wave.open(str(source) if isinstance(source, Path) else source, "rb") as w:
            width, channels, rate = w.getsampwidth(), w.getnchannels(), w.getframerate()
            raw = w.readframes(w.getnframes())
    except FileNotFoundError as err:
        raise ShopfloorError(f"audio file not found: {name}") from err
    except (wave.Error, EOFError) as err:
        raise ShopfloorError(f"{name} is not a PCM WAV file: {err}") from err
    dtypes = {1: np.uint8, 2: "<i2", 4: "<i4"}
    if width not in dtypes:
        raise ShopfloorError(f"{name}: {8 * width}-bit WAV is not supported (use 8, 16 or 32)")
    samples = np.frombuffer(raw, dtype=dtypes[width]).astype(np.float64)
    if width == 1:
        samples = (samples - 128) * 256
    elif width == 4:
        samples = samples / 65536
    return to_pcm16k(samples.reshape(-1, channels), rate)


class PcmSource:
    """PCM already in memory (a WAV file or stream), handed out in VAD-sized chunks."""

    def __init__(self, pcm: bytes, chunk_seconds: float = CHUNK_SECONDS) -> None:
        self._pcm = pcm
        self._step = int(SAMPLE_RATE * chunk_seconds) * 2
        self._closed = threading.Event()

    @classmethod
    def from_wav(cls, source: str | Path | BinaryIO) -> PcmSource:
        """A WAV file path or an open binary stream such as stdin."""
        if not isinstance(source, str | Path):
            source = io.BytesIO(source.read())  # wave needs seek; pipes cannot
        return cls(read_wav(source))

    def chunks(self) -> Iterator[bytes]:
        for start in range(0, len(self._pcm), self._step):
            if self._closed.is_set():
                return
            yield self._pcm[start : start + self._step]

    def close(self) -> None:
        self._closed.set()


class WavDirectory:
    """A directory of WAVs where each order consumes the next file (sorted by name).

    This is how headless runs and tests answer orders: `--audio-in DIR`.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise ShopfloorError(f"audio input directory not found: {self.directory}")
        self._files = sorted(self.directory.glob("*.wav"))
        self._lock = threading.Lock()

    def next_source(self) -> PcmSource | None:
        """The next answer, or None when the directory is used up."""
        with self._lock:
            if not self._files:
                return None
            return PcmSource.from_wav(self._files.pop(0))


def find_input_device(device: int | str | None = None) -> int | None:
    """Index of the input device `device` (an index or a name; default: the system's
    default input), or None when there is none (or no PortAudio). Through ALSA that may be
    any PCM of the ALSA configuration, a plugin that reads a file included."""
    try:
        import sounddevice as sd
    except OSError:  # the PortAudio library itself is missing
        return None
    try:
        info = sd.query_devices(kind="input") if device is None else sd.query_devices(device)
    except (sd.PortAudioError, ValueError):  # no such (or no default) input device
        return None
    return int(info["index"]) if info and info.get("max_input_channels", 0) > 0 else None


class MicrophoneSource:
    """Live microphone through sounddevice, already at 16 kHz mono int16."""

    def __init__(self, device: int | None = None, max_seconds: float = 600.0) -> None:
        self.device = device
        self.max_seconds = max_seconds
        self._closed = threading.Event()

    def chunks(self) -> Iterator[bytes]:
        import sounddevice as sd

        frames = int(SAMPLE_RATE * CHUNK_SECONDS)
        limit = int(self.max_seconds / CHUNK_SECONDS)  # bounded even if nobody closes us
        try:
            stream = sd.RawInputStream(
                samplerate=SAMPLE_RATE, channels=1, dtype="int16", device=self.device,
                blocksize=frames,
            )
        except Exception as err:
            raise ShopfloorError(f"cannot open microphone: {err}") from err
        with stream:
            for _ in range(limit):
                if self._closed.is_set():
                    return
                data, _overflowed = stream.read(frames)
                yield bytes(data)

    def close(self) -> None:
        self._closed.set()


class DirectorySink:
    """Keeps every utterance as a numbered WAV: the headset stand-in on machines without one."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.played: list[Path] = []

    def play(self, wav: Path) -> None:
        target = self.directory / f"{len(self.played) + 1:04d}.wav"
        shutil.copyfile(wav, target)
        self.played.append(target)


class DeviceSink:
    """Plays utterances on the default (or given) output device and waits until done."""

    def __init__(self, device: int | None = None) -> None:
        self.device = device

    def play(self, wav: Path) -> None:
        import sounddevice as sd

        with wave.open(str(wav), "rb") as w:
            rate = w.getframerate()
            data = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
        try:
            sd.play(data, rate, device=self.device, blocking=True)
        except Exception as err:
            raise ShopfloorError(f"cannot play audio: {err}") from err
