"""`shopfloor say` and `shopfloor hear`: the speech HMI from the command line.

They let a person check the headset path without a running cell: render an order to a WAV,
or recognize a recorded answer the way the HMI node would.
"""

from __future__ import annotations

import argparse
import json
import sys

from hmi.asr import BACKENDS
from runtime.cli._common import security, security_options
from runtime.errors import ShopfloorError

# Every `shopfloor` call imports this module to build its parser, so the handlers import
# the speech stack (pyttsx3, numpy, scipy, pocketsphinx) and the bus themselves;
# hmi.asr itself is only names.


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `say` and `hear`."""
    p = subparsers.add_parser(
        "say",
        help="speak a text into a WAV file (pyttsx3 with espeak-ng)",
        description="Render TEXT as speech with pyttsx3 on the espeak-ng driver and write it "
        "to a WAV file. Works without a sound card.",
    )
    p.add_argument("text", metavar="TEXT", help="what to say, e.g. an order for the worker")
    p.add_argument("--out", required=True, metavar="FILE.wav", help="WAV file to write")
    p.add_argument("--voice", default=None,
                   help="espeak-ng voice identifier (default gmw/en-us; see espeak-ng --voices)")
    p.add_argument("--rate", type=int, default=None, help="speed in words per minute")
    p.add_argument("--json", action="store_true", help="print a JSON result")
    p.set_defaults(handler=_say)

    p = subparsers.add_parser(
        "hear",
        help="recognize a worker command in a WAV file",
        description="Recognize the first utterance in FILE.wav (any rate or channel count; "
        "converted to 16 kHz mono) and print the command: finish, repeat, problem, help, or "
        "none when the speech is not a command. Use - to read the WAV from standard input.",
    )
    p.add_argument("wav", metavar="FILE.wav", help="recorded answer, or - for stdin")
    _recognizer_options(p)
    p.add_argument("--json", action="store_true",
                   help='print {"command": ..., "text": ..., "latency_ms": ...}')
    p.set_defaults(handler=_hear)

    p = subparsers.add_parser(
        "hmi",
        help="run the worker's HMI (speech, or the text console) as a human agent",
        description="Run a human agent proxy on the bus whose orders reach the worker by "
        "speech (orders spoken, answers recognized) or by the text console. Without "
        "--audio-in it listens on the microphone; when no audio input device exists it says "
        "so once and uses the console. The YAML config holds cell, agent, bus and "
        "heartbeat_period, like `shopfloor agent human`.",
    )
    _agent_options(p)
    p.add_argument("--console", action="store_true", help="use the text console")
    p.add_argument("--audio-in", metavar="DIR",
                   help="answer each order with the next WAV of DIR (headless runs, tests)")
    p.add_argument("--audio-out", metavar="DIR",
                   help="keep spoken orders as WAVs in DIR instead of playing them")
    _recognizer_options(p)
    p.add_argument("--silence", type=float, default=30.0, metavar="S",
                   help="re-prompt after S seconds without speech (default 30)")
    p.set_defaults(handler=_hmi)

    p = subparsers.add_parser(
        "console",
        help="run the worker's text console as a human agent (no audio)",
        description="Run a human agent proxy on the bus whose orders appear in this "
        "terminal. Type finish, repeat, problem <reason> or status. The same as "
        "`shopfloor hmi --console`: what a cell falls back to without audio.",
    )
    _agent_options(p)
    p.set_defaults(handler=_hmi, console=True, audio_in=None, audio_out=None,
                   backend="pocketsphinx", vosk_model=None, silence=30.0)


def _recognizer_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=BACKENDS, default="pocketsphinx",
                   help="recognizer: pocketsphinx (built-in model, default) or vosk")
    p.add_argument("--vosk-model", metavar="DIR", default=None,
                   help="vosk model directory (default: $SHOPFLOOR_VOSK_MODEL)")


def _agent_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="agent config (YAML)")
    p.add_argument("--templates", metavar="FILE", default=None,
                   help="YAML order templates overriding the defaults")
    security_options(p, "the config's agent (the worker)")


def _say(args: argparse.Namespace) -> int:
    from hmi.tts import DEFAULT_RATE, DEFAULT_VOICE, Pyttsx3Speaker

    speaker = Pyttsx3Speaker(voice=args.voice or DEFAULT_VOICE, rate=args.rate or DEFAULT_RATE)
    out = speaker.to_wav(args.text, args.out)
    if args.json:
        print(json.dumps({"out": str(out), "text": args.text}))
    else:
        print(f"wrote {out}")
    return 0


def _hear(args: argparse.Namespace) -> int:
    from hmi.asr.recognizer import make_recognizer
    from hmi.audio import PcmSource

    source = PcmSource.from_wav(sys.stdin.buffer if args.wav == "-" else args.wav)
    recognizer = make_recognizer(args.backend, args.vosk_model)
    heard = recognizer.recognize(source)
    if args.json:
        print(json.dumps(heard.to_json()))
    elif heard.command:
        print(f"{heard.command}  (heard {heard.text!r}, {heard.latency_ms:.0f} ms)")
    else:
        print(f"no command  (heard {heard.text!r})" if heard.text else "no speech")
    return 0


def _hmi(args: argparse.Namespace) -> int:
    from agents.human import HumanProxy
    from agents.journal import configured_journal
    from agents.protocol import AgentConfig, serve
    from hmi.phrasing import Phrasebook
    from hmi.responders import build_responder

    config = AgentConfig.load(args.config, security(args))
    options = dict(config.options)
    journal = configured_journal(options.pop("journal", None), config.cell, config.agent,
                                 config.source)
    if options:
        raise ShopfloorError(f"{config.source}: unknown key(s) {', '.join(sorted(options))}")
    responder = build_responder(
        Phrasebook(args.templates), console=args.console, audio_in=args.audio_in,
        audio_out=args.audio_out, backend=args.backend, vosk_model=args.vosk_model,
        silence_s=args.silence,
    )

    def make(bus, conf: AgentConfig) -> HumanProxy:
        return HumanProxy(bus, conf.agent, responder, conf.heartbeat_period, journal=journal)

    return serve(config, make, "hmi")
