"""Test utterances made offline: flite and espeak-ng voices at several speeds, 16 kHz mono.

Each utterance is padded with half a second of room noise on both sides, as a headset
microphone would deliver it; digital silence is not what a recognizer meets in a cell.
The noise comes from a seeded generator, so a test hears the same audio on every run;
benchmarks/asr.py draws several seeds to measure how much a verdict depends on the noise.
Used by the ASR tests and by benchmarks/asr.py, so both measure the same audio.
"""

from __future__ import annotations

import re
import subprocess
import tempfile
import wave
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmi.audio import read_wav

FLITE_VOICES = ("kal16", "awb", "rms", "slt")  # 16 kHz voices; plain kal is 8 kHz
FLITE_STRETCH = (0.85, 1.0, 1.2)  # duration stretch: fast, normal, slow
ESPEAK_VOICES = ("en-us", "en-gb", "en-gb-scotland", "en-gb-x-rp")
ESPEAK_SPEED = (150, 175, 200)  # words per minute; 175 is espeak-ng's default

COMMAND_WORDS = ("finish", "repeat", "problem", "i cannot", "help")
SENTENCES = ("the weather is nice today", "please bring the box to the table")
DISTRACTORS = ("finished?", "fish", "finland", "spanish", "fin", "furnish", *SENTENCES)
# A held-out check (benchmarks/asr.py --held-out): voices, speeds and words the tests never
# use, so that tuning on the test corpus cannot hide a recognizer that only learned it.
HELD_OUT_DISTRACTORS = ("punish", "vanish", "banish", "finished", "finishing", "finest",
                        "fresh", "finish it", "the finish")


@dataclass(frozen=True)
class Voice:
    """One synthetic speaker: engine, voice name and speed setting."""

    engine: str
    name: str
    speed: float

    @property
    def label(self) -> str:
        return f"{self.engine}-{self.name}-{self.speed:g}"


def all_voices() -> list[Voice]:
    """Every voice and speed combination (24): 4 flite and 4 espeak-ng voices x 3 speeds."""
    flite = [Voice("flite", v, s) for v in FLITE_VOICES for s in FLITE_STRETCH]
    espeak = [Voice("espeak", v, s) for v in ESPEAK_VOICES for s in ESPEAK_SPEED]
    return flite + espeak


def held_out_voices() -> list[Voice]:
    """Sixteen voices outside `all_voices`: other espeak-ng variants, other flite speeds."""
    espeak = [Voice("espeak", v, s) for v in ("en-us+f3", "en-us+m3", "en-029", "en-gb-x-gbclan")
              for s in (160, 190)]
    flite = [Voice("flite", v, s) for v in FLITE_VOICES for s in (0.92, 1.1)]
    return espeak + flite


def some_voices(n: int) -> list[Voice]:
    """An evenly spread subset, so quick tests still cover both engines and all speeds."""
    voices = all_voices()
    step = max(1, len(voices) // n)
    return voices[::step][:n]


def synthesize(text: str, voice: Voice, out: Path, noise_level: float = 0.003,
               seed: int = 0) -> Path:
    """Speak `text` with `voice` into `out` as a 16 kHz mono 16-bit WAV with noise padding.
    The noise depends on `seed`, the text and the voice only."""
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.wav"
        if voice.engine == "flite":
            cmd = ["flite", "-voice", voice.name, "--setf", f"duration_stretch={voice.speed}",
                   "-t", text, "-o", str(raw)]
        else:
            cmd = ["espeak-ng", "-v", voice.name, "-s", str(int(voice.speed)), "-w", str(raw),
                   text]
        subprocess.run(cmd, check=True, capture_output=True)
        speech = Path(tmp) / "speech.wav"
        _sox(str(raw), "-r", "16000", "-c", "1", "-b", "16", str(speech),
             "gain", "-n", "-6", "pad", "0.5", "0.7")
        pcm = np.frombuffer(read_wav(speech), dtype=np.int16)
    key = zlib.crc32(f"{seed}|{text}|{voice.label}".encode())
    _write(out, pcm.astype(np.float64) + _noise(len(pcm), noise_level, key))
    return out


def silence(out: Path, seconds: float = 2.0, noise_level: float = 0.003, seed: int = 0
            ) -> Path:
    """Room noise and nothing else: must never be taken for a command."""
    _write(out, _noise(int(seconds * 16000), noise_level, seed))
    return out


def _noise(samples: int, level: float, seed: int) -> np.ndarray:
    """White noise peaking at `level` of full scale (RMS level/3), as sox's `synth
    whitenoise vol level` makes it."""
    noise = np.random.default_rng(seed).normal(0.0, level / 3, samples)
    return np.clip(noise, -level, level) * 32767


def _write(out: Path, signal: np.ndarray) -> None:
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(np.clip(np.round(signal), -32768, 32767).astype(np.int16).tobytes())


def corpus(words: tuple[str, ...] | list[str], voices: list[Voice], out_dir: Path,
           seed: int = 0) -> list[tuple[str, Voice, Path]]:
    """Synthesize every word with every voice; returns (word, voice, path) triples."""
    out_dir.mkdir(parents=True, exist_ok=True)
    items = []
    for word in words:
        # "finished?" and "finished" are different texts: keep the "?" in the file name.
        slug = "_".join(re.findall(r"[a-z0-9]+", word.lower())) + ("_q" if "?" in word else "")
        for voice in voices:
            path = out_dir / f"{slug}__{voice.label}__s{seed}.wav"
            if not path.exists():
                synthesize(word, voice, path, seed=seed)
            items.append((word, voice, path))
    return items


def _sox(*args: str) -> None:
    # -R: sox dithers when it writes 16 bits; repeatable mode keeps that dither the same.
    subprocess.run(["sox", "-R", "-q", *args], check=True, capture_output=True)


