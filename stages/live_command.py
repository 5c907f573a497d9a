"""The ``visemesh live`` command: the session's face speaks what a microphone (or a file played
at its real rate) says, in the player page, as it is heard.

Plugged into the engine's CLI through the ``visemesh.commands`` entry point (pyproject.toml).
It runs what the player page needs first (``visemesh run SESSION --only player``: cached
stages are reused), serves the page and its cues on 127.0.0.1 (`LiveServer`), and recognises
the audio live (`visemesh.speech.live_take`). ``--print`` leaves the page out and prints the
cues as Rhubarb TSV lines for other programs; ``--record DIR`` keeps the take as a session that
``visemesh run DIR`` renders to video.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pipeline import InputError

SETUP = "live needs audio: pass --mic (a microphone) or --file speech.wav [--realtime]"


def register_live(subparsers) -> None:
    p = subparsers.add_parser(
        "live",
        help="the face speaks what the microphone hears, in the player page",
        description=__doc__.split("\n\n")[0].replace("\n", " "),
    )
    p.add_argument("session", type=Path, help="session folder (with session.toml)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--mic", action="store_true", help="listen to a microphone")
    source.add_argument("--file", type=Path, metavar="AUDIO", help="listen to a recording")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="--file: at its real rate, as a microphone would give it (else as fast as it goes)",
    )
    p.add_argument("--device", default=None, help="--mic: the input device's name or number")
    p.add_argument(
        "--text",
        type=Path,
        metavar="FILE",
        help="the text the speaker will read (UTF-8): the face follows the reading, and each "
        "utterance read is aligned with its words",
    )
    p.add_argument("--port", type=int, default=8765, help="127.0.0.1 port (0: any free one)")
    p.add_argument(
        "--print",
        action="store_true",
        dest="print_cues",
        help="no page: print the cues as Rhubarb TSV lines (time, shape) to stdout",
    )
    p.add_argument("--record", type=Path, metavar="DIR", help="keep the take as a session")
    p.add_argument(
        "--no-wait",
        action="store_true",
        help="--file: start at once instead of when the first page connects",
    )
    p.set_defaults(handler=handle_live)


def handle_live(args: argparse.Namespace) -> int:
    if not args.mic and args.file is None:
        print(f"visemesh: error: {SETUP}", file=sys.stderr)
        return 2
    return live(args)  # the command line prints a PipelineError as one line


def live(args: argparse.Namespace) -> int:
    from pipeline.session import load_session
    from stages.session_schema import SESSION_SCHEMA
    from visemesh.speech.timeline import Params as TimelineParams
    from visemesh.speech.visemes import inventory_table

    session = load_session(args.session, SESSION_SCHEMA)
    fps = float(session.setting("render.fps"))
    visemes, _, table = inventory_table(session.setting("session.visemes"))
    min_frames = float(
        session.params.get("timeline", {}).get(
            "min_segment_frames", TimelineParams().min_segment_frames
        )
    )
    if args.file is not None and not args.file.is_file():
        raise InputError(f"{args.file}: no such audio file; pass a recording to --file")
    if args.record is not None:
        from visemesh.speech.live_take import check_record_folder

        check_record_folder(args.record)  # before the take: it cannot be heard again
    text = None
    if args.text is not None:
        try:
            text = args.text.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(
                f"{args.text}: cannot read the text ({exc}); pass a UTF-8 text file to --text"
            ) from None
    blocks = audio_source(args)
    server = None
    if not args.print_cues:
        server = start_page(args, session, fps, list(visemes))
        if server is None:
            return 1
    printer = TsvPrinter() if args.print_cues else None

    def on_cue(cue: dict) -> None:
        if server is not None:
            server.send(cue)
        if printer is not None:
            printer.cue(cue)

    if server is not None and args.file is not None and not args.no_wait:
        print(f"visemesh: waiting for a page at {server.url}", file=sys.stderr, flush=True)
        while server.pages == 0:
            time.sleep(0.02)
    from visemesh.speech.live_take import run_take, take_cues_tsv

    take = run_take(
        paused_while(blocks, server, args),
        table,
        on_cue=on_cue,
        on_start=server.begin if server is not None else lambda start_ms: None,
        text=text,
    )
    if server is not None:
        server.end()
        time.sleep(0.2)  # the last acks
    log = take_log(take, server)
    figures = log.get("page_latency_ms")
    if figures:
        print(
            f"visemesh: {len(take.cues)} cues in {take.duration_s:.1f} s of audio; page "
            f"latency p50 {figures['p50']:.0f} ms, p95 {figures['p95']:.0f} ms",
            file=sys.stderr,
        )
    if args.record is not None:
        from visemesh.speech.live_take import write_take

        write_take(
            args.record,
            take,
            session.folder,
            take_session_toml(session, args.record),
            take_cues_tsv(take, min_frames, fps),
            log,
        )
        print(
            f"visemesh: the take is in {args.record}; `visemesh run {args.record}` renders it",
            file=sys.stderr,
        )
    if server is not None:
        server.stop()
    return 130 if take.interrupted else 0


def audio_source(args: argparse.Namespace):
    from visemesh.devices.audio_input import file_blocks, microphone_blocks

    if args.file is not None:
        return file_blocks(args.file, realtime=args.realtime)
    return microphone_blocks(args.device)


def start_page(args, session, fps: float, visemes: list[str]):
    """Run what the page needs (cached stages reused), then serve it; None if the run failed."""
    from pipeline.cli import main as visemesh_main
    from visemesh.rendering.live_server import LiveServer

    workspace = Path(getattr(args, "workspace", None) or "workspace")
    command = ["run", str(session.folder), "--only", "player", "--workspace", str(workspace)]
    if visemesh_main(command) != 0:
        return None
    server = LiveServer(
        workspace / "out" / session.name,
        {
            "fps": fps,
            "interpolation": session.setting("render.interpolation"),
            "visemes": visemes,
        },
        args.port,
    )
    server.start()
    print(f"visemesh: live page at {server.url}", file=sys.stderr, flush=True)
    return server


def paused_while(blocks, server, args):
    """A file's blocks, held while no page is connected (it resumes where it was); a
    microphone goes on, as the speaker does."""
    for block in blocks:
        if server is not None and args.file is not None and server.pages == 0:
            print("visemesh: the page went away; waiting for it", file=sys.stderr, flush=True)
            while server.pages == 0:
                time.sleep(0.02)
        yield block


class TsvPrinter:
    """Rhubarb TSV lines (``time<TAB>shape``) for each change of Rhubarb's shape, in time order."""

    def __init__(self) -> None:
        from visemesh.speech.phonemes import TABLES

        self._shapes = TABLES["rhubarb"]
        self._last: tuple[float, str] | None = None

    def cue(self, cue: dict) -> None:
        shape = self._shapes[cue["phone"]]
        if self._last is not None and (shape == self._last[1] or cue["time_s"] < self._last[0]):
            return
        self._last = (cue["time_s"], shape)
        print(f"{cue['time_s']:.2f}\t{shape}", flush=True)


def take_log(take, server) -> dict:
    """What the take did: its cues (as sent, with when each reached the page) and figures."""
    import numpy as np

    log = {
        "duration_s": round(take.duration_s, 3),
        "interrupted": take.interrupted,
        "cues": take.cues,
    }
    if server is not None and server.start_ms is not None:
        received = {a["id"]: a["received_ms"] for a in server.acks if "id" in a}
        latencies = []
        for sent in server.cues:
            if sent["id"] in received:
                moment = received[sent["id"]] - (server.start_ms + sent["time_s"] * 1000)
                latencies.append(moment)
                sent["received_ms"] = received[sent["id"]]
        log["cues"] = server.cues
        if latencies:
            log["page_latency_ms"] = {
                "p50": float(np.percentile(latencies, 50)),
                "p95": float(np.percentile(latencies, 95)),
                "count": len(latencies),
            }
    return log


def take_session_toml(session, folder: Path) -> str:
    """The session's settings with [speech] naming the take's audio and phones, and a name of
    its own (its outputs beside the session's, not over them)."""
    from pipeline.session import toml_value
    from visemesh.speech.live_take import TAKE_AUDIO, TAKE_LABELS

    values = dict(session.values)
    values.update(
        {
            "session.name": f"{session.name}-{Path(folder).name}",
            "speech.audio": TAKE_AUDIO,
            "speech.labels": TAKE_LABELS,
            "speech.transcript": "",
        }
    )
    sections: dict[str, list[str]] = {}
    for key, value in values.items():
        section, name = key.split(".", 1)
        if isinstance(value, Path):
            value = str(value)
        sections.setdefault(section, []).append(f"{name} = {toml_value(value)}")
    lines = ["# a live take of " + session.name + " (visemesh live --record)"]
    for section, rows in sections.items():
        lines += ["", f"[{section}]", *rows]
    for stage, fields in session.params.items():
        lines += ["", f"[params.{stage}]"]
        lines += [f"{name} = {toml_value(value)}" for name, value in fields.items()]
    return "\n".join(lines) + "\n"
