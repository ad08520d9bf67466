"""Lesson files: a lesson as JSON, read into the one op that installs it and written back from a
scene (docs/lesson-file.md).

A lesson file is a JSON object::

    {"format": "lattice-lesson", "version": 1, "title": "...", "steps": [step, ...]}

where each step has the fields of ``lesson.step.add`` without ``index`` (docs/protocol.md
section 15): ``step`` and ``camera`` are required; ``title``, ``text``, ``nodes``,
``annotations``, ``incisions`` and ``segment`` are optional. Reading a file gives a
``lesson.set`` op, validated as the server will validate it, so a bad file is refused whole,
with the field at fault named, before anything is sent; the ids it names must exist in the
session it is loaded into (the server checks that). Writing gives the file of a scene's lesson
with every field spelled out, which reads back to the same lesson.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from session.fields import OpRejected
from session.ops import validate
from session.optypes.lesson import lesson_of, step_fields
from session.state import Scene

FORMAT = "lattice-lesson"
VERSION = 1
#: A lesson is installed by one op, and an op travels in one frame (docs/protocol.md section 8).
MAX_FILE_BYTES = 256 * 1024
_KEYS = ("format", "version", "title", "steps")


class LessonFileError(ValueError):
    """A lesson file that cannot be read; the message names the place and what is wrong."""


def read_lesson(data: str | bytes, *, name: str = "the lesson file") -> dict:
    """The ``lesson.set`` op of a lesson file (normalised, as ``ops.validate`` returns it).

    Args:
        data: the file's text or bytes (untrusted): at most MAX_FILE_BYTES, UTF-8 JSON.
        name: how messages name the file.

    Raises:
        LessonFileError naming the file and the problem: too large, not UTF-8, not JSON (with
        line and column), another format or version, an unknown key, or a field the op's
        validation refuses (``steps[2].camera.fov=0.0 is outside [0.001, 179.0]``).
    """
    size = len(data.encode("utf-8") if isinstance(data, str) else data)
    if size > MAX_FILE_BYTES:
        raise LessonFileError(f"{name} has {size} bytes; a lesson holds at most {MAX_FILE_BYTES}")
    try:
        text = data if isinstance(data, str) else data.decode("utf-8")
        doc = json.loads(text)
    except UnicodeDecodeError as exc:
        raise LessonFileError(f"{name} is not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise LessonFileError(
            f"{name} is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    if not isinstance(doc, Mapping):
        raise LessonFileError(f"{name} is not a JSON object")
    if doc.get("format") != FORMAT:
        raise LessonFileError(f"{name} is not a lesson file (format is not {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise LessonFileError(
            f"{name} has version {doc.get('version')!r}; this reader knows version {VERSION}"
        )
    for key in doc:
        if key not in _KEYS:
            raise LessonFileError(f"{name} has an unknown key {key!r}")
    op = {"type": "lesson.set", "title": doc.get("title", ""), "steps": doc.get("steps")}
    try:
        return validate(op, stamped=False)
    except OpRejected as exc:
        raise LessonFileError(f"{name}: {exc.message}") from None


def write_lesson(scene: Scene) -> str:
    """The lesson file of the scene's lesson (JSON text, two-space indented, newline at the
    end); a scene without a lesson gives a file with no steps."""
    lesson = lesson_of(scene)
    steps = []
    for step in lesson.steps:
        fields = step_fields(step)
        cam = fields["camera"]
        fields["camera"] = {k: list(v) if isinstance(v, tuple) else v for k, v in cam.items()}
        fields["nodes"] = [list(pair) for pair in step.nodes]
        fields["annotations"] = list(step.annotations)
        fields["incisions"] = list(step.incisions)
        fields["segment"] = None if step.segment is None else list(step.segment)
        steps.append(fields)
    doc = {"format": FORMAT, "version": VERSION, "title": lesson.title, "steps": steps}
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"
