"""A toy pipeline that exercises the engine without faces: tiny text files in, text files out.

    capture[l]  (source)  -> raw.txt        one per letter of [session] letters
                                            (PIPELINE_TAKES: acquired from a "device" file
                                            into the session's scans/<l>.txt first)
    clean[l]              -> clean.txt      upper-cases capture[l]
    fit[l]                -> fit.txt        clean[l] + fit[neutral] (neutral = first letter)
    words                 -> words.txt      session file [text] words, repeated
    summary               -> summary.txt    every fit + words; ctx.map over the letters
    shout                 -> shout.txt      words, upper-cased

Params make a stage sleep (for kill tests) or fail (for failure tests).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline import DeviceError, Over, Pipeline, Stage, session_file, setting


@dataclass(frozen=True)
class SessionSection:
    name: str = setting("")
    letters: tuple[str, ...] = setting(["a", "b", "c"])


@dataclass(frozen=True)
class TextSection:
    words: str = session_file("words.txt")
    port: str = setting("nowhere")
    scans: str = session_file("scans/{letter}.txt")
    takes: str = session_file("scans/{letter}.take.json", optional=True)


@dataclass(frozen=True)
class RenderSection:
    fps: int = setting(30)
    scale: float = setting(1.0)


SCHEMA = {"session": SessionSection, "text": TextSection, "render": RenderSection}
LETTERS = Over(
    "letters",
    "letter",
    lambda setting: (tuple(setting("session.letters")), {"neutral": setting("session.letters")[0]}),
)


@dataclass(frozen=True)
class NoParams:
    pass


@dataclass(frozen=True)
class CleanParams:
    repeat: int = 1
    gain: float = 1.0
    sleep_s: float = 0.0


@dataclass(frozen=True)
class WordsParams:
    repeat: int = 2
    fail: bool = False


def run_capture(ctx, params) -> None:
    ctx.output("raw").write_text(f"scan of {ctx.item}\n")


def run_clean(ctx, params) -> None:
    text = ctx.input("raw").read_text().upper() * params.repeat
    out = ctx.output("clean")
    out.write_text(text[: len(text) // 2])
    if params.sleep_s:
        marker = os.environ.get("TOY_MARKER")
        if marker:
            open(marker, "w").close()
        time.sleep(params.sleep_s)
    out.write_text(text + f"gain {params.gain}\n")


def run_fit(ctx, params) -> None:
    neutral = ctx.input("neutral")
    base = "itself\n" if neutral is None else neutral.read_text()
    ctx.output("fit").write_text(ctx.input("clean").read_text() + "on " + base)


def shout_line(text: str) -> str:
    return text.upper()


def run_summary(ctx, params) -> None:
    fits = ctx.input("fits")
    lines = ctx.map(shout_line, [fits[i].read_text() for i in ctx.items("letters")])
    words = ctx.input("words").read_text()
    folder = ctx.output("pages")
    for i, line in zip(ctx.items("letters"), lines):
        (folder / f"{i}.txt").write_text(line)
    ctx.output("summary").write_text("".join(lines) + words + f"fps {ctx.setting('render.fps')}\n")


def run_words(ctx, params) -> None:
    if params.fail:
        raise ValueError("asked to fail")
    ctx.output("words").write_text(ctx.input("words").read_text() * params.repeat)


def run_shout(ctx, params) -> None:
    ctx.output("shout").write_text(ctx.input("words").read_text().upper())


CAPTURE = Stage(
    name="capture",
    version=1,
    params=NoParams,
    run=run_capture,
    over="letters",
    source=True,
    outputs={"raw": "raw.txt"},
    unkeyed=("text.port",),
)
CLEAN = Stage(
    name="clean",
    version=1,
    params=CleanParams,
    run=run_clean,
    over="letters",
    inputs={"raw": "capture.raw"},
    outputs={"clean": "clean.txt"},
)
FIT = Stage(
    name="fit",
    version=1,
    params=NoParams,
    run=run_fit,
    over="letters",
    inputs={"clean": "clean.clean", "neutral": "fit[neutral].fit"},
    outputs={"fit": "fit.txt"},
    publish={"fit": "fits/{letter}.txt"},
)
WORDS = Stage(
    name="words",
    version=1,
    params=WordsParams,
    run=run_words,
    inputs={"words": "session:text.words"},
    outputs={"words": "words.txt"},
)
SUMMARY = Stage(
    name="summary",
    version=1,
    params=NoParams,
    run=run_summary,
    inputs={"fits": "fit.fit", "words": "words.words"},
    settings=("render.fps",),
    outputs={"summary": "summary.txt", "pages": "pages/"},
    publish={"summary": "summary.txt", "pages": "pages/"},
)
SHOUT = Stage(
    name="shout",
    version=1,
    params=NoParams,
    run=run_shout,
    inputs={"words": "words.words"},
    outputs={"shout": "shout.txt"},
    publish={"shout": "shout.txt"},
)


def acquire_take(targets, setting, params, item) -> str:
    """The toy's device is a text file at [text] port; a take is its text and the letter."""
    device = Path(setting("text.port"))
    if not device.is_file():
        raise DeviceError(f"{device}: nothing answers; connect the device")
    text = device.read_text()
    targets["scan"].write_text(f"{text.strip()} {item}\n")
    targets["take"].write_text(f'{{"device": "{device.name}"}}\n')
    return f"took {item} from {device.name}"


def recover_take(outputs, targets) -> str:
    targets["scan"].write_bytes(outputs["raw"].read_bytes())
    targets["take"].write_text('{"device": "recovered"}\n')
    return "recovered the take kept only in the cache"


def run_capture_take(ctx, params) -> None:
    ctx.output("raw").write_text(ctx.input("scan").read_text())


CAPTURE_TAKES = Stage(
    name="capture",
    version=1,
    params=NoParams,
    run=run_capture_take,
    over="letters",
    source=True,
    inputs={"scan": "session:text.scans", "take": "session:text.takes"},
    outputs={"raw": "raw.txt"},
    unkeyed=("text.port",),
    acquire=acquire_take,
    acquiring=lambda setting: True,
    acquires=("scan", "take"),
    recover=recover_take,
)

STAGES = (CAPTURE, CLEAN, FIT, WORDS, SUMMARY, SHOUT)
PIPELINE = Pipeline(stages=STAGES, session_schema=SCHEMA, mappings=(LETTERS,))
# clean at VERSION 2 with the very same output: downstream must stay cached (early cutoff).
PIPELINE_CLEAN_V2 = Pipeline(
    stages=tuple(replace(s, version=2) if s is CLEAN else s for s in STAGES),
    session_schema=SCHEMA,
    mappings=(LETTERS,),
)
# capture takes its scans from a device into the session folder, keyed by their bytes.
PIPELINE_TAKES = Pipeline(
    stages=(CAPTURE_TAKES,) + STAGES[1:], session_schema=SCHEMA, mappings=(LETTERS,)
)
