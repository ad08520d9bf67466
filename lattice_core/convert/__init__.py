"""Dense triangle mesh -> Lattice mesh (design note sections 3-4).

Pipeline of :func:`convert_with_report`:

1. :func:`lattice_core.clean.clean_mesh`: merge seams, drop degenerate/duplicate faces, make the
   mesh manifold and consistently oriented, report holes and components.
2. :func:`lattice_core.simplify.simplify`: QEM with rounded positions, run once down to the
   smallest face count the search may need; any face count above it is a replay.
3. :func:`lattice_core.features.merge_quads` (optional) and sharp-feature creases
   (:func:`lattice_core.features.crease_weights`, optional).
4. Global inverse rounding (:func:`lattice_core.inverse.inverse_round`): lattice vertices whose
   rounded points are the QEM points.
5. Iterated closest-point fitting (:func:`lattice_core.fit.fit_to_dense`), both directions,
   point-to-plane plus a little point-to-point, with a decaying umbrella regulariser.
6. Quantisation by the codec with the fewest position bits that keep the surface within a
   small share of the error budget; with a tolerance, the grid then coarsens while the
   measured distances stay within the bounds. The returned mesh is the decoded one, so the
   report describes exactly what the ``.lat`` file holds.

Modules: :mod:`~lattice_core.convert.search` (entry points, the search over face counts, the
grid), :mod:`~lattice_core.convert.candidate` (one face count: fit, encode, measure),
:mod:`~lattice_core.convert.hausdorff` (sharpening and growth for a Hausdorff bound),
:mod:`~lattice_core.convert.cli` (``lattice convert``). Dense files are read by
:func:`lattice_core.dense.read_dense`.
"""

from lattice_core.convert.cli import add_parser
from lattice_core.convert.search import (
    ConversionReport,
    ConversionResult,
    convert,
    convert_with_report,
)

__all__ = ["ConversionReport", "ConversionResult", "add_parser", "convert", "convert_with_report"]
