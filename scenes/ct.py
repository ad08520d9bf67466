"""The CT scene: a head scan shown as cross-sections of the skin and bone reconstructed from it.

The VTK headsq scan (``headsq.nrrd``) is attached as a volume of the session; its skin and bone
were reconstructed from the same samples (``ct_skin.lat``, ``ct_bone.lat``), so the slice
planes cut the models exactly where the surfaces cross them. The scene opens on the planes: the
skin faded, the bone hidden (it would hide them; one click shows it), the axial plane below the
nose and the sagittal plane through the midline, with the soft-tissue window.
"""

from __future__ import annotations

from scenes.stage import Stage

TITLE = "CT slices with the model"
ABOUT = (
    "A head scan (VTK headsq) with the skin and bone reconstructed from it. Move the axial, "
    "coronal and sagittal planes through the models, switch the window between bone, soft "
    "tissue and brain, show the bone (Models) and fade the skin to see the planes inside it."
)
#: The first view of the screenshot in docs/scenes.md: eye and target, world mm.
VIEW = ((250.0, -300.0, 300.0), (0.0, 0.0, -20.0))

SKIN = (0.96, 0.80, 0.69)
BONE = (0.93, 0.89, 0.80)
#: Windows (width, level) for this scan, whose samples are not Hounsfield units: air is
#: about 0, soft tissue a narrow peak at 1000-1125, bone from 1150 (the iso level VTK's
#: examples use) to about 2600.
PRESETS = {
    "bone": [2000.0, 1600.0],
    "soft_tissue": [400.0, 1050.0],
    "brain": [150.0, 1060.0],
}


async def build(stage: Stage) -> None:
    entry = await stage.volume("headsq.nrrd")
    skin = await stage.model("ct_skin.lat")
    bone = await stage.model("ct_bone.lat")
    i, j, k = entry.shape
    window, level = PRESETS["soft_tissue"]
    await stage.submit(
        {
            "type": "node.add",
            "node": "bone",
            "model": bone,
            "name": "Bone",
            "color": list(BONE),
            "visible": False,
        },
        {
            "type": "node.add",
            "node": "skin",
            "model": skin,
            "name": "Skin",
            "color": list(SKIN),
            "opacity": 0.35,
        },
        {
            "type": "volume.add",
            "volume": "ct",
            "data": entry.sha256,
            "name": "Head CT (VTK headsq)",
            "presets": PRESETS,
        },
        {"type": "volume.window", "volume": "ct", "window": window, "level": level},
        {
            "type": "volume.slice",
            "volume": "ct",
            "axis": "axial",
            "index": 3 * k // 5,
            "shown": True,
        },
        {
            "type": "volume.slice",
            "volume": "ct",
            "axis": "sagittal",
            "index": i // 2,
            "shown": True,
        },
        {"type": "volume.slice", "volume": "ct", "axis": "coronal", "index": j // 2},
        {"type": "chat.post", "text": f"{TITLE}: {ABOUT}"},
    )
