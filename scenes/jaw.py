"""The jaw scene: the real mandible moving against the fixed maxilla, with its motion trails.

The ArtiSynth mandible and maxilla come from one subject in one frame (``mandible.lat``,
``maxilla.lat``, ``upper_teeth.lat``: the maxilla's teeth are its closed components), so at rest
(the track's first pose is the identity) the teeth meet. The mandible plays the hinge-open-chew
motion simulated by the ArtiSynth jaw model (``jaw_hingeopenchew.json``: what ``lattice track
import --resample 0.01`` makes of its 1 ms poses) as a track, in a loop on the shared timeline,
slowed to a quarter so the eye can follow it. Three trails show the paths of the lower incisal
point (the one whose path fits the recorded incisal path best, ``jaw_landmarks.json``) and of
the top of each condyle.
"""

from __future__ import annotations

from scenes.stage import Stage

TITLE = "Mandibular movement"
ABOUT = (
    "The mandible and maxilla of one subject (ArtiSynth jaw model, from cone-beam CT) with the "
    "jaw's hinge-open-chew motion playing in a loop, the paths of the lower incisor and of both "
    "condyles drawn over it: pause, scrub and slow it down together."
)

BONE = (0.93, 0.89, 0.80)
TEETH = (0.98, 0.97, 0.94)
INCISOR = (1.0, 0.78, 0.1)
#: Colour and trail id of each condyle, by side of the model's x axis (the frame names no side).
CONDYLES = {"+x": ((0.3, 0.8, 1.0), "condyle_plus_x"), "-x": ((1.0, 0.4, 0.7), "condyle_minus_x")}
#: Shared playback rate: the 0.8 s motion takes 3.2 s, slow enough to follow.
RATE = 0.25
#: The screenshot in docs/scenes.md: from the front and the right, at the widest opening.
VIEW = ((170.0, -230.0, 80.0), (0.0, 0.0, 50.0))
SHOT_AT = 0.31


async def build(stage: Stage) -> None:
    mandible = await stage.model("mandible.lat")
    maxilla = await stage.model("maxilla.lat")
    teeth = await stage.model("upper_teeth.lat")
    track = stage.json("jaw_hingeopenchew.json")  # a track.add op, as lattice track import writes
    landmarks = stage.json("jaw_landmarks.json")
    nodes = (
        ("maxilla", maxilla, "Maxilla", BONE),
        ("upper_teeth", teeth, "Upper teeth", TEETH),
        ("mandible", mandible, "Mandible", BONE),
    )
    trails = [
        ("incisor", landmarks["incisor"]["point"], "Lower incisor", INCISOR),
        *(
            (CONDYLES[side][1], point, f"Condyle ({side})", CONDYLES[side][0])
            for side, point in landmarks["condyles"].items()
        ),
    ]
    await stage.submit(
        *(
            {"type": "node.add", "node": node, "model": sha, "name": name, "color": list(color)}
            for node, sha, name, color in nodes
        ),
        track,
        *(
            {
                "type": "trail.add",
                "trail": trail,
                "node": "mandible",
                "point": point,
                "name": name,
                "color": list(color),
            }
            for trail, point, name, color in trails
        ),
        {"type": "chat.post", "text": f"{TITLE}: {ABOUT}"},
        {"type": "playback.rate", "rate": RATE},
        {"type": "playback.play", "loop": True},
    )
