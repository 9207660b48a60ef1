"""The recognizer's front end: mains hum and steady machine noise taken out of the stream
before the endpointer and the decoders see it.

A factory is not quiet: motors hum at the mains frequency and its harmonics, fans and
compressors add broadband noise, at 10-20 dB under the speech. Left in, the endpointer never
hears the worker stop, the decoder finds words in the noise after "finish" ("finish if") and
the energy check that "finish" was all that was said measures the noise, not the speech.

Two stages, both streaming with a fixed delay, so nothing waits for the end of the word:

1. a high-pass filter (4th-order Butterworth at `highpass_hz`) removes the hum's fundamental
   and its first harmonic; speech below it carries little that tells words apart;
2. spectral subtraction with a floor: the noise spectrum is tracked over the frames that are
   not much louder than it (it follows a machine that starts or stops within a second or two),
   and each frequency bin keeps `1 - oversubtract * noise / power` of its amplitude, never
   less than `floor`. The floor keeps the remaining noise smooth instead of "musical",
   which the decoders would take for speech.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from hmi.audio import SAMPLE_RATE

FRAME = 512  # 32 ms analysis frames
HOP = FRAME // 2


class NoiseSuppressor:
    """Streaming hum and noise removal on 16 kHz int16 PCM; output lags input by one hop.

    `reset` forgets the noise estimate and filter state, for a new source."""

    def __init__(self, highpass_hz: float = 130.0, oversubtract: float = 2.0,
                 floor: float = 0.12, adapt: float = 0.92, speech_ratio: float = 4.0) -> None:
        self._sos = butter(4, highpass_hz, btype="highpass", fs=SAMPLE_RATE, output="sos")
        self._over = oversubtract
        self._floor = floor
        self._adapt = adapt
        self._speech_ratio = speech_ratio
        # sqrt-Hann analysis and synthesis at 50 % overlap sum to exactly one.
        self._window = np.sqrt(np.hanning(FRAME + 1)[:FRAME])
        self.reset()

    def reset(self) -> None:
        """A new source: fresh filter state and noise estimate."""
        self._zi = sosfilt_zi(self._sos) * 0.0
        self._input = np.zeros(FRAME - HOP)  # the last frame's second half
        self._output = np.zeros(FRAME - HOP)  # overlap-add tail still to be completed
        self._pending = np.zeros(0)
        self._noise: np.ndarray | None = None
        self._frames_seen = 0

    def process(self, pcm: bytes) -> bytes:
        """Clean one chunk; returns the cleaned audio that is complete so far (whole hops)."""
        samples = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
        filtered, self._zi = sosfilt(self._sos, samples, zi=self._zi)
        self._pending = np.concatenate([self._pending, filtered])
        out = []
        while self._pending.size >= HOP:
            hop, self._pending = self._pending[:HOP], self._pending[HOP:]
            frame = np.concatenate([self._input, hop])
            self._input = hop
            out.append(self._frame(frame))
        if not out:
            return b""
        cleaned = np.concatenate(out)
        return np.clip(np.round(cleaned), -32768, 32767).astype(np.int16).tobytes()

    def _frame(self, frame: np.ndarray) -> np.ndarray:
        spectrum = np.fft.rfft(frame * self._window)
        power = np.abs(spectrum) ** 2
        self._frames_seen += 1
        if self._noise is None:
            self._noise = power.copy()
        elif self._frames_seen <= 8:  # the first 0.15 s: the stream's own quiet start
            self._noise = np.minimum(self._noise, power) * 0.5 + self._noise * 0.5
        else:
            # Track the noise over bins not much louder than it; creep up slowly elsewhere,
            # so a machine that starts is learned within seconds, a word never.
            quiet = power < self._speech_ratio * self._noise
            mixed = self._adapt * self._noise + (1 - self._adapt) * power
            self._noise = np.where(quiet, mixed, self._noise * 1.002)
        gain = np.maximum(self._floor, 1.0 - self._over * self._noise / np.maximum(power, 1e-9))
        gain = np.sqrt(np.clip(gain, 0.0, 1.0))  # a power gain, applied to amplitudes
        frame_out = np.fft.irfft(spectrum * gain, FRAME) * self._window
        done = frame_out[:HOP] + self._output
        self._output = frame_out[HOP:]
        return done


VOICING = 0.35  # normalised autocorrelation at the pitch period: breath and noise stay
# under 0.3 here, the least periodic voice (espeak-ng en-gb-scotland) reaches 0.4-0.6
PITCH_FLOOR_HZ = 50  # deep voices go under 80 Hz (espeak-ng's announcer: 37-83 Hz)


def voiced(pcm: bytes) -> np.ndarray:
    """For each 10 ms frame of `pcm`, whether it is voiced: periodic at a voice's pitch
    (PITCH_FLOOR_HZ-400 Hz, normalised autocorrelation over VOICING, over a 40 ms window
    starting at the frame) and within 30 dB of the loudest frame. A breath, a click or a stop's
    release has no voice; every command word has a vowel of 100 ms or more."""
    x = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    frames_10ms = x.size // 160
    if x.size < 640:
        return np.zeros(frames_10ms, dtype=bool)
    x = np.concatenate([x, np.zeros(480)])  # so that the last frames have a window too
    frames = np.lib.stride_tricks.sliding_window_view(x, 640)[::160][:frames_10ms]
    frames = frames - frames.mean(1, keepdims=True)
    energy = (frames**2).sum(1)
    loud = energy > energy.max() / 1000
    corr = np.fft.irfft(np.abs(np.fft.rfft(frames, 1280)) ** 2, 1280)[:, :640]
    lags = corr[:, SAMPLE_RATE // 400 : SAMPLE_RATE // PITCH_FLOOR_HZ + 1]
    return loud & (lags.max(1) > VOICING * np.maximum(corr[:, 0], 1e-9))
