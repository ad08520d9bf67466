"""The jaw scene: the real mandible moving against the fixed maxilla.

The ArtiSynth mandible and maxilla come from one subject in one frame (``mandible.lat``,
``maxilla.lat``, ``upper_teeth.lat``: the maxilla's teeth are its closed components). The
mandible plays the hinge-open-chew motion simulated by the ArtiSynth jaw model
(``jaw_hingeopenchew.json``, a pose every 0.01 s) as a track, in a loop on the shared timeline.
"""

from __future__ import annotations

from scenes.stage import Stage

TITLE = "Mandibular movement"
ABOUT = (
    "The mandible and maxilla of one subject (ArtiSynth jaw model, from cone-beam CT) with the "
    "jaw's hinge-open-chew motion playing in a loop: pause, scrub and slow it down together."
)

BONE = (0.93, 0.89, 0.80)
TEETH = (0.98, 0.97, 0.94)
#: The screenshot in docs/scenes.md: from the front and the right, at the widest opening.
VIEW = ((170.0, -230.0, 80.0), (0.0, 0.0, 50.0))
SHOT_AT = 0.31


async def build(stage: Stage) -> None:
    mandible = await stage.model("mandible.lat")
    maxilla = await stage.model("maxilla.lat")
    teeth = await stage.model("upper_teeth.lat")
    track = stage.json("jaw_hingeopenchew.json")
    nodes = (
        ("maxilla", maxilla, "Maxilla", BONE),
        ("upper_teeth", teeth, "Upper teeth", TEETH),
        ("mandible", mandible, "Mandible", BONE),
    )
    await stage.submit(
        *(
            {"type": "node.add", "node": node, "model": sha, "name": name, "color": list(color)}
            for node, sha, name, color in nodes
        ),
        {
            "type": "track.add",
            "track": "hinge_open_chew",
            "node": "mandible",
            "times": track["times"],
            "poses": track["poses"],
        },
        {"type": "chat.post", "text": f"{TITLE}: {ABOUT}"},
        {"type": "playback.play", "loop": True},
    )
