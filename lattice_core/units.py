"""Length units of model positions: the names lattice files, X3D and the converter accept.

A ``.lat`` file records its unit in its header (``codec.encode(units=...)``); conversion keeps
the input's unit (``lattice convert --units``, default :data:`DEFAULT_UNITS`), volumes are in
millimetres, and X3D/glTF exports state it as a length conversion factor to metres.
"""

from __future__ import annotations

DEFAULT_UNITS = "mm"
#: Unit -> metres per unit.
UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "um": 1e-6, "in": 0.0254}
#: The names X3D UNIT statements give those units (the conversion factor is what counts).
UNIT_NAMES = {
    "m": "metre",
    "cm": "centimetre",
    "mm": "millimetre",
    "um": "micrometre",
    "in": "inch",
}


def unknown_units(units: object) -> str | None:
    """None for a known unit, else the message saying what is wrong with ``units``."""
    if isinstance(units, str) and units in UNIT_TO_METRES:
        return None
    return f"units={units!r} unknown; expected one of {sorted(UNIT_TO_METRES)}"
