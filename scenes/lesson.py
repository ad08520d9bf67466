"""The lesson scene: a cleft-lip repair taught step by step on a teaching model derived from a
real face scan.

The models, tracks, marks and the lesson come from ``scenes/assets/lesson*`` (rebuilt from
../shared/data by ``python -m scenes.lesson_assets``; the geometry is scenes/cleft_model.py):
the face with a unilateral cleft, the rotation and advancement flaps as nodes of their own with
the keyframes that close the cleft, the wound bed behind it and the repaired lip, the
landmarks as pins and the incision lines of a Millard rotation-advancement repair, and a
seven-step lesson that the presenter walks the conference through. The session opens on its
first step.
"""

from __future__ import annotations

from typing import Any, Protocol

TITLE = "Cleft-lip repair lesson (teaching model)"
ABOUT = (
    "A teaching model derived from a real face scan (VTK fran): a unilateral cleft cut into "
    "the upper lip, the incision lines of a rotation-advancement repair, the skin flaps they "
    "free and their rotation that closes the cleft, and the repaired lip. Walk through it with "
    "Next and Previous in the Lesson panel; everyone follows."
)
#: The screenshot in docs/scenes.md: the step it shows, and its timeline position (s).
SHOT_STEP = "design"


class LessonStage(Protocol):
    """What :func:`build` needs from the session it fills (scenes.stage.Stage)."""

    async def model(self, name: str) -> str: ...

    def json(self, name: str) -> dict: ...

    async def submit(self, *ops: dict) -> int: ...


def ops(content: dict, models: dict[str, str]) -> list[dict[str, Any]]:
    """The ops that fill an empty session with the lesson scene.

    Args:
        content: ``lesson.json`` (scenes/lesson_assets.py writes it).
        models: node id -> sha256 of its model in the server's store.
    """
    out: list[dict[str, Any]] = []
    for node, spec in content["nodes"].items():
        out.append(
            {
                "type": "node.add",
                "node": node,
                "model": models[node],
                "name": spec["name"],
                "color": spec["color"],
                "visible": False,
            }
        )
    for track, spec in content["tracks"].items():
        out.append({"type": "track.add", "track": track, **spec})
    for ann, spec in content["annotations"].items():
        out.append(
            {
                "type": "annotation.add",
                "annotation": ann,
                "anchor": [spec["node"], *spec["anchor"]],
                "text": spec["text"],
            }
        )
    for inc, spec in content["incisions"].items():
        out.append({"type": "incision.add", "incision": inc, **spec})
    lesson = content["lesson"]
    out.append({"type": "lesson.set", "title": lesson["title"], "steps": lesson["steps"]})
    out.append({"type": "chat.post", "text": f"{TITLE}: {ABOUT}"})
    out.append({"type": "lesson.go", "step": lesson["steps"][0]["step"]})
    return out


async def build(stage: LessonStage) -> None:
    content = stage.json("lesson.json")
    models = {node: await stage.model(spec["model"]) for node, spec in content["nodes"].items()}
    await stage.submit(*ops(content, models))
