"""`shopfloor enroll WORKER`: teach the speech HMI one worker's voice.

A few samples of each command (WAV files, or spoken into the microphone) become a voice
profile; the HMI then takes a command the recognizer found only "finish-like" when it
matches the worker's own samples of that command and no other (hmi/asr/enrolment.py).
The profile also keeps the word embeddings of the "finish", "yes" and "no" samples
(hmi/asr/embedding.py): with the learned detector on, the worker's finish candidates are
scored by the detector fused with them (hmi/asr/fusion.py).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from runtime.errors import ShopfloorError

DEFAULT_COMMANDS = ("finish", "yes", "no", "repeat", "problem")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `enroll`."""
    p = subparsers.add_parser(
        "enroll",
        help="enrol a worker's voice for the speech HMI (a few samples of each command)",
        description="Build WORKER's voice profile from a few samples of each command. "
        "With --samples DIR the samples are WAVs named COMMAND-N.wav (e.g. finish-1.wav, "
        "yes-2.wav); with --mic each command is asked for --count times on the microphone. "
        "The profile goes to --profiles DIR (default $SHOPFLOOR_VOICE_PROFILES or "
        "~/.local/share/shopfloor/voices); `shopfloor hmi` and `shopfloor hear --worker` "
        "use it. It keeps cepstral templates of every command and the word embeddings "
        "of the finish, yes and no samples (the enrolled fusion with the finish detector).",
    )
    p.add_argument("worker", metavar="WORKER", help="the worker's name (the agent id)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--samples", metavar="DIR", help="directory of COMMAND-N.wav files")
    source.add_argument("--mic", action="store_true", help="record the samples now")
    p.add_argument("--commands", default=",".join(DEFAULT_COMMANDS),
                   help=f"commands to enrol, comma separated (default {','.join(DEFAULT_COMMANDS)})")
    p.add_argument("--count", type=int, default=3, help="with --mic: samples per command")
    p.add_argument("--device", default=None, help="with --mic: input device index or name")
    p.add_argument("--profiles", metavar="DIR", default=None, help="where profiles are kept")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(handler=_enroll)


def _enroll(args: argparse.Namespace) -> int:
    from hmi.asr.enrolment import enrol, profile_path

    commands = [c.strip() for c in args.commands.split(",") if c.strip()]
    target = profile_path(args.worker, args.profiles)
    samples = _from_directory(Path(args.samples), commands) if args.samples else _from_mic(
        commands, args.count, args.device)
    profile = enrol(args.worker, samples)
    profile.save(target)
    result = {"worker": args.worker, "profile": str(target),
              "samples": {c: len(v) for c, v in samples.items()},
              "embedded": {c: len(e) for c, e in profile.embeddings.items()}}
    if args.json:
        print(json.dumps(result))
    else:
        counts = ", ".join(f"{c} x{n}" for c, n in result["samples"].items())
        embedded = ", ".join(f"{c} x{n}" for c, n in result["embedded"].items()) or "none"
        print(f"enrolled {args.worker} ({counts}; word embeddings: {embedded}) -> {target}")
    return 0


def _from_directory(directory: Path, commands: list[str]) -> dict[str, list[bytes]]:
    from hmi.audio import read_wav

    if not directory.is_dir():
        raise ShopfloorError(f"enrolment samples directory not found: {directory}")
    samples: dict[str, list[bytes]] = {c: [] for c in commands}
    for path in sorted(directory.glob("*.wav")):
        match = re.fullmatch(r"(.+?)[-_]\d+", path.stem)
        if match and match.group(1) in samples:
            samples[match.group(1)].append(read_wav(path))
    missing = [c for c, v in samples.items() if len(v) < 2]
    if missing:
        raise ShopfloorError(f"{directory}: need at least two samples (COMMAND-N.wav) of "
                             f"{', '.join(missing)}")
    return samples


def _from_mic(commands: list[str], count: int, device: str | None) -> dict[str, list[bytes]]:
    from hmi.asr.recognizer import make_recognizer
    from hmi.audio import MicrophoneSource, find_input_device

    if count < 2:
        raise ShopfloorError(f"--count must be at least 2, got {count}")
    spec = int(device) if device and device.isdigit() else device
    found = find_input_device(spec)
    if found is None:
        raise ShopfloorError(f"no audio input device {device or '(default)'}")
    recognizer = make_recognizer(finish_detector=False)  # its endpointer cuts each sample
    chunks = MicrophoneSource(found, max_seconds=30.0 * count * len(commands)).chunks()
    samples: dict[str, list[bytes]] = {}
    for command in commands:
        for k in range(1, count + 1):
            print(f"say {command!r} ({k}/{count})", file=sys.stderr, flush=True)
            if recognizer.listen(chunks, timeout_s=15.0) is None:
                raise ShopfloorError(f"no speech heard for {command!r} within 15 s")
            samples.setdefault(command, []).append(recognizer.last_utterance)
    return samples
