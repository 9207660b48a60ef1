"""Test utterances made offline: flite and espeak-ng voices at several speeds, 16 kHz mono.

Each utterance is padded with half a second of room noise on both sides, as a headset
microphone would deliver it; digital silence is not what a recognizer meets in a cell.
Used by the ASR tests and by benchmarks/asr.py, so both measure the same audio.
"""

from __future__ import annotations

import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

FLITE_VOICES = ("kal16", "awb", "rms", "slt")  # 16 kHz voices; plain kal is 8 kHz
FLITE_STRETCH = (0.85, 1.0, 1.2)  # duration stretch: fast, normal, slow
ESPEAK_VOICES = ("en-us", "en-gb", "en-gb-scotland", "en-gb-x-rp")
ESPEAK_SPEED = (150, 175, 200)  # words per minute; 175 is espeak-ng's default

COMMAND_WORDS = ("finish", "repeat", "problem", "i cannot", "help")
SENTENCES = ("the weather is nice today", "please bring the box to the table")
DISTRACTORS = ("finished?", "fish", "finland", "spanish", "fin", "furnish", *SENTENCES)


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


def some_voices(n: int) -> list[Voice]:
    """An evenly spread subset, so quick tests still cover both engines and all speeds."""
    voices = all_voices()
    step = max(1, len(voices) // n)
    return voices[::step][:n]


def synthesize(text: str, voice: Voice, out: Path, noise_level: float = 0.003) -> Path:
    """Speak `text` with `voice` into `out` as a 16 kHz mono 16-bit WAV with noise padding."""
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
        seconds = float(_sox_out("soxi", "-D", str(speech)))
        noise = Path(tmp) / "noise.wav"
        _sox("-n", "-r", "16000", "-c", "1", "-b", "16", str(noise),
             "synth", f"{seconds}", "whitenoise", "vol", f"{noise_level}")
        _sox("-m", "-v", "1", str(speech), "-v", "1", str(noise), str(out))
    return out


def silence(out: Path, seconds: float = 2.0, noise_level: float = 0.003) -> Path:
    """Room noise and nothing else: must never be taken for a command."""
    _sox("-n", "-r", "16000", "-c", "1", "-b", "16", str(out),
         "synth", f"{seconds}", "whitenoise", "vol", f"{noise_level}")
    return out


def corpus(words: tuple[str, ...] | list[str], voices: list[Voice], out_dir: Path
           ) -> list[tuple[str, Voice, Path]]:
    """Synthesize every word with every voice; returns (word, voice, path) triples."""
    out_dir.mkdir(parents=True, exist_ok=True)
    items = []
    for word in words:
        slug = "_".join(re.findall(r"[a-z0-9]+", word.lower()))
        for voice in voices:
            path = out_dir / f"{slug}__{voice.label}.wav"
            if not path.exists():
                synthesize(word, voice, path)
            items.append((word, voice, path))
    return items


def _sox(*args: str) -> None:
    subprocess.run(["sox", "-q", *args], check=True, capture_output=True)


def _sox_out(*args: str) -> str:
    return subprocess.run(list(args), check=True, capture_output=True, text=True).stdout.strip()
