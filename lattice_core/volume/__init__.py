"""From CT/MR volumes to surfaces: reading, segmentation, contours, surfaces, slice images.

Everything works in the volume's world millimetres (DICOM patient LPS, the NIfTI affine, the NRRD
space), so slices and models made from one volume line up. The dense surface step
(:func:`reconstruct_surface`) needs only numpy/scipy/scikit-image; :func:`reconstruct` adds the
conversion to a Lattice mesh (``lattice_core.convert``).
"""

from lattice_core.volume.bounded import MAX_VOLUME_BYTES
from lattice_core.volume.contours import (
    ContourSlice,
    ContourStack,
    character_point_contours,
    segmentation_contours,
)
from lattice_core.volume.data import Progress, Volume, VolumeError
from lattice_core.volume.nrrd import read_nrrd, write_nrrd
from lattice_core.volume.phantom import HeadGeometry, head_phantom
from lattice_core.volume.readers import read_volume
from lattice_core.volume.reconstruct import (
    DenseSurface,
    reconstruct,
    reconstruct_surface,
    reconstruct_surface_with_info,
    reconstruct_with_report,
)
from lattice_core.volume.segment import Segmentation, segment
from lattice_core.volume.slices import SliceImage, extract_slice, write_slice_png
from lattice_core.volume.surface import marching_cubes_surface, taubin_smooth
from lattice_core.volume.tiling import tile_contour_stack

__all__ = [
    "MAX_VOLUME_BYTES",
    "ContourSlice",
    "ContourStack",
    "DenseSurface",
    "HeadGeometry",
    "Progress",
    "Segmentation",
    "SliceImage",
    "Volume",
    "VolumeError",
    "character_point_contours",
    "extract_slice",
    "head_phantom",
    "marching_cubes_surface",
    "read_nrrd",
    "read_volume",
    "reconstruct",
    "reconstruct_surface",
    "reconstruct_surface_with_info",
    "reconstruct_with_report",
    "segment",
    "segmentation_contours",
    "taubin_smooth",
    "tile_contour_stack",
    "write_nrrd",
    "write_slice_png",
]
