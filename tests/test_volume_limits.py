"""Volume readers refuse what a header claims beyond the limit, before allocating it.

Every attack of issue 18 item 4 is built here at a small size (with ``--max-volume-bytes``
lowered where the real one would take long to build) and checked twice: in process, the
refusal and its message (one table, one row per attack); and through the real ``lattice
slices`` command in a subprocess, its exit status 2, the ``lattice: error:`` line and its peak
memory against the same command on a tiny valid file of the same format.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import json
import random
import re
import struct
import sys
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest

from lattice_core.volume import VolumeError, read_volume
from lattice_core.volume.bounded import MAX_VOLUME_BYTES, check_claim, inflate_into
from lattice_core.volume.cli import byte_size
from tests.memory import MB, python_command, run_measured
from tests.test_volume_readers import write_series

# A refused file may cost its reader no more than this above a tiny valid file's run: the bombs
# below would take 256 MB to 17 GB each without the limits.
MEMORY_MARGIN = 40 * MB
# Address space of the measured commands: a regression fails with MemoryError, not by taking
# the machine's memory (Python with numpy, scipy and VTK maps about 400 MB up front).
ADDRESS_SPACE = 3 << 30

NRRD_HEAD = "NRRD0004\ndimension: 3\ntype: uchar\nendian: little\n"


# -- attack builders: each writes its file(s) under tmp and returns (path, read_volume kwargs) --


def nifti_claiming_2048_cubed(tmp: Path):
    """The probe's file: a 1,352-byte .nii whose header claims 2048^3 int16 (17.2 GB)."""
    header = nib.Nifti1Header()
    header.set_data_shape((2048, 2048, 2048))
    header.set_data_dtype(np.int16)
    header["vox_offset"] = 352
    path = tmp / "huge.nii"
    path.write_bytes(header.binaryblock + b"\0" * 4 + b"\1" * 1000)
    assert path.stat().st_size == 1352
    return path, {}


def nifti_extension_bomb(tmp: Path):
    """A .nii.gz whose one extension inflates to 128 MB (nibabel reads extensions whole)."""
    header = nib.Nifti1Header()
    header.set_data_shape((4, 4, 4))
    header.set_data_dtype(np.uint8)
    esize = 128 * MB
    header["vox_offset"] = 352 + esize
    body = header.binaryblock + b"\1\0\0\0" + struct.pack("<ii", esize, 6)
    compressor = zlib.compressobj(9, zlib.DEFLATED, 31)
    parts = [compressor.compress(body)]
    parts += [compressor.compress(bytes(1 << 20)) for _ in range(128)]
    parts.append(compressor.flush())
    path = tmp / "ext.nii.gz"
    path.write_bytes(b"".join(parts))
    return path, {"max_bytes": 16 * MB}


def dicom_slice_at_1e12(tmp: Path, fill_missing: bool):
    """11 slices 2.5 mm apart, one of them moved to z = 1e12 mm."""
    volume = np.zeros((8, 8, 11), np.float32)
    paths = write_series(tmp / "ct", volume)
    ds = pydicom.dcmread(paths[-1])
    ds.ImagePositionPatient = [-100.0, -120.0, 1e12]
    ds.save_as(paths[-1])
    return tmp / "ct", {"fill_missing": fill_missing}


def dicom_zip_bomb(tmp: Path):
    """A zip of a DICOM series plus a member that inflates to 128 MB."""
    series = write_series(tmp / "ct", np.zeros((8, 8, 3), np.float32))
    path = tmp / "ct.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for file in series:
            archive.write(file, file.name)
        archive.writestr("padding.bin", bytes(128 * MB))
    assert path.stat().st_size < MB
    return path, {"max_bytes": 16 * MB}


def _concatenated(stream: bytes, times: int) -> bytes:
    return stream * times  # several gzip members / bzip2 streams: readers must follow all


def nrrd_gzip_bomb(tmp: Path):
    """sizes 64^3 uchar (256 kB), gzip data that inflate to 256 MB."""
    path = tmp / "gz.nrrd"
    member = gzip.compress(bytes(16 * MB), compresslevel=9, mtime=0)
    path.write_bytes(
        (NRRD_HEAD + "sizes: 64 64 64\nencoding: gzip\n\n").encode() + _concatenated(member, 16)
    )
    return path, {}


def nrrd_bzip2_bomb(tmp: Path):
    """sizes 64^3 uchar (256 kB), bzip2 data that inflate to 256 MB."""
    path = tmp / "bz.nrrd"
    stream = bz2.compress(bytes(8 * MB), 9)
    path.write_bytes(
        (NRRD_HEAD + "sizes: 64 64 64\nencoding: bzip2\n\n").encode() + _concatenated(stream, 32)
    )
    return path, {}


def nrrd_ten_million_files(tmp: Path):
    """The probe's header: ``data file: slice%d.raw 1 10000000 1``."""
    path = tmp / "many.nhdr"
    path.write_text(
        NRRD_HEAD + "sizes: 10000000 1 1\nencoding: raw\ndata file: slice%d.raw 1 10000000 1\n"
    )
    return path, {}


def nrrd_sizes_claim(tmp: Path):
    """A header claiming 4096^3 doubles (550 GB) over 8 bytes of data."""
    path = tmp / "big.nrrd"
    path.write_bytes(b"NRRD0004\ndimension: 3\ntype: double\nsizes: 4096 4096 4096\n"
                     b"encoding: raw\n\n" + bytes(8))  # fmt: skip
    return path, {}


def _secret(tmp: Path) -> Path:
    secret = tmp / "secret.raw"
    secret.write_bytes(b"patient list: do not read" + bytes(39))  # 64 bytes = 4^3 uchar
    return secret


def nrrd_absolute_data_file(tmp: Path):
    secret = _secret(tmp)
    (tmp / "h").mkdir()
    path = tmp / "h" / "abs.nhdr"
    path.write_text(NRRD_HEAD + f"sizes: 4 4 4\nencoding: raw\ndata file: {secret}\n")
    return path, {}


def nrrd_parent_data_file(tmp: Path):
    _secret(tmp)
    (tmp / "h").mkdir()
    path = tmp / "h" / "up.nhdr"
    path.write_text(NRRD_HEAD + "sizes: 4 4 4\nencoding: raw\ndata file: ../secret.raw\n")
    return path, {}


def nrrd_symlinked_data_file(tmp: Path):
    secret = _secret(tmp)
    (tmp / "h").mkdir()
    (tmp / "h" / "slice.raw").symlink_to(secret)
    path = tmp / "h" / "link.nhdr"
    path.write_text(NRRD_HEAD + "sizes: 4 4 4\nencoding: raw\ndata file: slice.raw\n")
    return path, {}


META_HEAD = "ObjectType = Image\nNDims = 3\nElementType = MET_UCHAR\n"


def metaimage_dimsize(tmp: Path):
    """The probe's header: ``DimSize = 100000 100000 100000`` (VTK aborted on it)."""
    path = tmp / "huge.mha"
    path.write_bytes((META_HEAD + "DimSize = 100000 100000 100000\nElementDataFile = LOCAL\n")
                     .encode() + bytes(64))  # fmt: skip
    return path, {}


def metaimage_compressed_size(tmp: Path):
    """CompressedDataSize claiming a terabyte of compressed input."""
    path = tmp / "cds.mha"
    data = zlib.compress(bytes(64))
    path.write_bytes((META_HEAD + "DimSize = 4 4 4\nCompressedData = True\n"
                      "CompressedDataSize = 1000000000000\nElementDataFile = LOCAL\n").encode()
                     + data)  # fmt: skip
    return path, {}


def metaimage_zlib_bomb(tmp: Path):
    """DimSize 4^3 with zlib data that inflate to 256 MB."""
    data = _concatenated(zlib.compress(bytes(16 * MB), 9), 16)
    path = tmp / "bomb.mha"
    path.write_bytes((META_HEAD + f"DimSize = 4 4 4\nCompressedData = True\n"
                      f"CompressedDataSize = {len(data)}\nElementDataFile = LOCAL\n").encode()
                     + data)  # fmt: skip
    return path, {}


def metaimage_twice(tmp: Path):
    """DimSize given twice: small first, huge second (readers differ on which one wins)."""
    path = tmp / "twice.mha"
    path.write_bytes((META_HEAD + "DimSize = 4 4 4\nDimSize = 100000 100000 100000\n"
                      "ElementDataFile = LOCAL\n").encode() + bytes(64))  # fmt: skip
    return path, {}


def metaimage_outside(tmp: Path):
    _secret(tmp)
    (tmp / "h").mkdir()
    path = tmp / "h" / "up.mhd"
    path.write_text(META_HEAD + "DimSize = 4 4 4\nElementDataFile = ../secret.raw\n")
    return path, {}


def _npy_header(shape: tuple[int, ...], dtype: str) -> bytes:
    text = repr({"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
    text += " " * (-(len(text) + 11) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode()


def npy_huge_shape(tmp: Path):
    """A .npy whose header claims 100000^3 int16 (2 PB)."""
    path = tmp / "huge.npy"
    path.write_bytes(_npy_header((100000, 100000, 100000), "<i2") + bytes(64))
    return path, {"spacing": (1.0, 1.0, 1.0)}


def npy_short(tmp: Path):
    """Within the limit, but more than the file holds (np.load would allocate it first)."""
    path = tmp / "short.npy"
    path.write_bytes(_npy_header((512, 512, 512), "<f4") + bytes(64))
    return path, {"spacing": (1.0, 1.0, 1.0)}


ATTACKS: dict[str, tuple[Callable, str]] = {
    "nifti-2048^3": (nifti_claiming_2048_cubed, r"huge\.nii: the header claims 2048 x 2048 x "
                     r"2048 samples of 2 bytes = 17\.2 GB .*the limit is 2\.1 GB .*max_bytes"),
    "nifti-extension": (nifti_extension_bomb, r"NIfTI extensions claim 134\.2 MB .*max_bytes"),
    "dicom-z=1e12": (lambda tmp: dicom_slice_at_1e12(tmp, False),
                     r"399999999978 slice\(s\) missing: gap of 999999999947\.500 mm "
                     r"between 52\.500 and 1000000000000\.000 mm"),
    "dicom-z=1e12-fill": (lambda tmp: dicom_slice_at_1e12(tmp, True),
                          r"span 399999999989 slices of 2\.500 mm; at most 65536"),
    "dicom-zip": (dicom_zip_bomb, r"zip member 'padding\.bin' declares 134\.2 MB"),
    "nrrd-gzip": (nrrd_gzip_bomb, r"gzip data expand to more than the 262\.1 kB"),
    "nrrd-bzip2": (nrrd_bzip2_bomb, r"bzip2 data expand to more than the 262\.1 kB"),
    "nrrd-files": (nrrd_ten_million_files, r"lists 10000000 files; 1\.\.65536 are accepted"),
    "nrrd-sizes": (nrrd_sizes_claim, r"'sizes' claims 4096 x 4096 x 4096 samples of 8 bytes"),
    "nrrd-absolute": (nrrd_absolute_data_file, r"data file '/.*secret\.raw' is outside"),
    "nrrd-parent": (nrrd_parent_data_file, r"data file '\.\./secret\.raw' is outside"),
    "nrrd-symlink": (nrrd_symlinked_data_file, r"data file 'slice\.raw' is outside"),
    "metaimage-dimsize": (metaimage_dimsize, r"DimSize claims 100000 x 100000 x 100000"),
    "metaimage-compressed-size": (metaimage_compressed_size,
                                  r"CompressedDataSize = 1000000000000 but cds\.mha holds"),
    "metaimage-zlib": (metaimage_zlib_bomb, r"gzip data expand to more than the 64 bytes"),
    "metaimage-twice": (metaimage_twice, r"field DimSize is given twice"),
    "metaimage-outside": (metaimage_outside, r"data file '\.\./secret\.raw' is outside"),
    "npy-shape": (npy_huge_shape, r"the \.npy header claims 100000 x 100000 x 100000 samples"),
    "npy-short": (npy_short, r"claims 536\.9 MB .* but the file holds 64 bytes of data"),
}  # fmt: skip


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_claims_over_the_limit_are_refused(tmp_path, attack):
    build, message = ATTACKS[attack]
    path, kwargs = build(tmp_path)
    with pytest.raises(VolumeError, match=message) as err:
        read_volume(path, **kwargs)
    assert "do not read" not in str(err.value)


# -- the real command, measured -----------------------------------------------------------------


def _tiny(tmp: Path, kind: str):
    """A valid 4^3 (8^3 x 11 for DICOM) volume of each format: the baseline runs."""
    data = np.arange(64, dtype=np.uint8).reshape(4, 4, 4)
    if kind == "nifti":
        nib.save(nib.Nifti1Image(data, np.eye(4)), tmp / "ok.nii.gz")
        return tmp / "ok.nii.gz", {}
    if kind == "dicom":
        write_series(tmp / "ok", np.zeros((8, 8, 11), np.float32))
        return tmp / "ok", {}
    if kind == "nrrd":
        (tmp / "ok.nrrd").write_bytes((NRRD_HEAD + "sizes: 4 4 4\nencoding: gzip\n\n").encode()
                                      + gzip.compress(data.tobytes()))  # fmt: skip
        return tmp / "ok.nrrd", {}
    if kind == "metaimage":
        (tmp / "ok.mha").write_bytes((META_HEAD + "DimSize = 4 4 4\nElementDataFile = LOCAL\n")
                                     .encode() + data.tobytes())  # fmt: skip
        return tmp / "ok.mha", {}
    np.save(tmp / "ok.npy", data)
    return tmp / "ok.npy", {"spacing": (1.0, 1.0, 1.0)}


def _slices_args(path: Path, kwargs: dict, out: Path) -> list[str]:
    args = ["slices", str(path), "--index", "0", "-o", str(out)]
    if "spacing" in kwargs:
        args += ["--spacing", ",".join(str(s) for s in kwargs["spacing"])]
    if kwargs.get("fill_missing"):
        args.append("--fill-missing")
    if "max_bytes" in kwargs:
        args += ["--max-volume-bytes", str(kwargs["max_bytes"])]
    return args


def _check_refusal(name: str, code: int, stderr: str, out: Path) -> None:
    message = ATTACKS[name][1]
    assert code == 2, stderr
    assert stderr.startswith("lattice: error: ") and stderr.count("\n") == 1, stderr
    assert re.search(message, stderr), stderr
    assert not out.exists()


# Runs in one subprocess: each command through lattice_cli.main, with the process's
# high-water mark restarted before it, so that each run's own peak above its starting RSS is read.
_WORKER = """
import contextlib, gc, io, json, sys
from lattice_cli import main
from tests.memory import current_rss, peak_rss, reset_peak_rss
import os
for name, argv in json.loads(sys.argv[1]):
    gc.collect()
    reset_peak_rss(os.getpid())
    before = current_rss(os.getpid())
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    extra = peak_rss(os.getpid()) - before
    print(json.dumps([name, code, err.getvalue(), extra]), flush=True)
"""


def test_lattice_slices_refuses_every_attack_in_bounded_memory(tmp_path):
    """Every row of the table through ``lattice slices``: exit 2, one ``lattice: error:`` line,
    and no more memory above the process's resting size than a tiny valid file of the format
    costs (plus ``MEMORY_MARGIN``). Tiny files of every format run first, twice (the first run
    of a format pays for its imports)."""
    runs, outputs = [], {}
    for kind in ("nifti", "dicom", "nrrd", "metaimage", "npy"):
        folder = tmp_path / f"tiny-{kind}"
        folder.mkdir()
        path, kwargs = _tiny(folder, kind)
        for n in range(2):
            runs.append((f"{kind}-tiny-{n}", _slices_args(path, kwargs, folder / f"{n}.png")))
    for name, (build, _) in ATTACKS.items():
        folder = tmp_path / name
        folder.mkdir()
        path, kwargs = build(folder)
        outputs[name] = folder / "x.png"
        runs.append((name, _slices_args(path, kwargs, outputs[name])))
    result = run_measured(
        [sys.executable, "-c", _WORKER, json.dumps(runs)],
        cwd=Path(__file__).resolve().parents[1],
        max_address_space=ADDRESS_SPACE,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    seen = {}
    for line in result.stdout.splitlines():
        name, code, stderr, extra = json.loads(line)
        seen[name] = (code, stderr, extra)
    assert len(seen) == len(runs)
    for name, (code, stderr, extra) in seen.items():
        if "-tiny-" in name:
            assert code == 0, stderr
            continue
        _check_refusal(name, code, stderr, outputs[name])
        baseline = seen[f"{name.split('-')[0]}-tiny-1"][2]
        assert extra < baseline + MEMORY_MARGIN, (
            f"{name}: took {extra / MB:.1f} MB above its resting size, a tiny valid file "
            f"{baseline / MB:.1f} MB"
        )


@pytest.mark.parametrize("attack", ["nifti-2048^3", "nrrd-gzip"])
def test_the_command_in_its_own_process_stays_at_a_tiny_files_peak(tmp_path, attack):
    """The same, as a user runs it: a fresh ``lattice slices`` process whose whole peak RSS is
    compared with a fresh run on a tiny valid file."""
    kind = attack.split("-")[0]
    (tmp_path / "tiny").mkdir()
    tiny, tiny_kwargs = _tiny(tmp_path / "tiny", kind)
    path, kwargs = ATTACKS[attack][0](tmp_path)

    def command(args: list[str]):
        return run_measured(python_command("lattice_cli", *args), max_address_space=ADDRESS_SPACE)

    baseline = command(_slices_args(tiny, tiny_kwargs, tmp_path / "ok.png"))
    assert baseline.returncode == 0, baseline.stderr
    run = command(_slices_args(path, kwargs, tmp_path / "x.png"))
    _check_refusal(attack, run.returncode, run.stderr, tmp_path / "x.png")
    assert run.peak_rss < baseline.peak_rss + MEMORY_MARGIN, (
        f"peak {run.peak_mb:.0f} MB vs {baseline.peak_mb:.0f} MB for a tiny valid file"
    )


# -- the helpers' own contracts -----------------------------------------------------------------


def test_claims_are_exact_products_and_name_the_limit():
    assert check_claim("f", "x", (1024, 1024, 512), 4, MAX_VOLUME_BYTES) == 2 << 30
    with pytest.raises(VolumeError, match=r"f: x claims 1024 x 1024 x 513 samples of 4 bytes"):
        check_claim("f", "x", (1024, 1024, 513), 4, MAX_VOLUME_BYTES)
    with pytest.raises(VolumeError, match=r"every size must be >= 1"):
        check_claim("f", "x", (4, 0, 4), 4, MAX_VOLUME_BYTES)
    # 2^64 samples would wrap a C integer to 0; Python's product does not.
    with pytest.raises(VolumeError, match="claims"):
        check_claim("f", "x", (1 << 32, 1 << 32, 1), 1, MAX_VOLUME_BYTES)
    with pytest.raises(VolumeError, match=r"max_bytes=0 must be a positive"):
        read_volume("x.npy", spacing=(1, 1, 1), max_bytes=0)


def test_inflate_into_fills_exactly_and_refuses_cut_or_extra(tmp_path):
    payload = np.random.default_rng(3).integers(0, 255, 3 << 20, dtype=np.uint8).tobytes()
    for encoding, data in (("gzip", gzip.compress(payload)), ("gzip", zlib.compress(payload)),
                           ("bzip2", bz2.compress(payload))):  # fmt: skip
        (tmp_path / "d").write_bytes(data)
        out = bytearray(len(payload) - 7)
        with (tmp_path / "d").open("rb") as handle:
            assert inflate_into(handle, encoding, memoryview(out), skip=7) == len(out)
        assert out == payload[7:]
        with (tmp_path / "d").open("rb") as handle, pytest.raises(VolumeError, match="expand"):
            inflate_into(handle, encoding, memoryview(bytearray(len(payload) - 8)), skip=7)
        (tmp_path / "d").write_bytes(data[: len(data) // 2])
        with (tmp_path / "d").open("rb") as handle, pytest.raises(VolumeError, match="cut short"):
            inflate_into(handle, encoding, memoryview(bytearray(len(payload))))


@pytest.mark.parametrize(
    ("text", "value"),
    [("1000000", 1000000), ("512M", 512 << 20), ("2G", 2 << 30), ("64KiB", 64 << 10),
     ("1.5g", 3 << 29)],
)  # fmt: skip
def test_max_volume_bytes_accepts_sizes_with_units(text, value):
    assert byte_size(text) == value


# -- every failure is a VolumeError -------------------------------------------------------------


def _seed_files(tmp: Path) -> list[tuple[Path, dict]]:
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp / "a.nii.gz")
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp / "a.nii")
    nrrd = NRRD_HEAD.replace("uchar", "short") + "sizes: 4 5 6\nencoding: gzip\n\n"
    (tmp / "g.nrrd").write_bytes(nrrd.encode() + gzip.compress(data.tobytes()))
    meta = META_HEAD.replace("UCHAR", "SHORT") + "DimSize = 4 5 6\nElementDataFile = LOCAL\n"
    (tmp / "m.mha").write_bytes(meta.encode() + data.tobytes())
    np.save(tmp / "n.npy", data)
    files = [(tmp / n, {}) for n in ("a.nii.gz", "a.nii", "g.nrrd", "m.mha")]
    return [*files, (tmp / "n.npy", {"spacing": (1.0, 1.0, 1.0)})]


_HEADER_LINES = [b"sizes: 99999 99999 99999", b"DimSize = -1 5 6", b"encoding: bzip2",
                 b"data file: ../x", b"line skip: 99", b"byte skip: -1", b"ElementDataFile = x\0",
                 b"CompressedData = True", b"HeaderSize = -1", b"dimension: x"]  # fmt: skip


def _mutate(raw: bytes, rng) -> bytes:
    b = bytearray(raw)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        if op < 0.5:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.65:
            del b[rng.randrange(1, len(b)) :]
        elif op < 0.8:
            at = rng.randrange(len(b))
            b[at:at] = bytes([rng.randrange(256)]) * rng.randint(1, 8)
        else:
            lines = bytes(b).split(b"\n")
            lines[rng.randrange(min(len(lines), 8))] = rng.choice(_HEADER_LINES)
            b = bytearray(b"\n".join(lines))
    return bytes(b)


def test_mutated_files_fail_with_a_volume_error_only(tmp_path):
    """Random byte flips, cuts, insertions and hostile header lines in valid files of every
    format: each read either works or raises VolumeError (what the CLI prints as one line)."""
    rng = random.Random(18)
    for path, kwargs in _seed_files(tmp_path):
        raw = path.read_bytes()
        bad = tmp_path / ("bad" + "".join(path.suffixes))
        for _ in range(150):
            bad.write_bytes(_mutate(raw, rng))
            with contextlib.suppress(VolumeError):
                read_volume(bad, max_bytes=1 << 24, **kwargs)


@pytest.mark.filterwarnings("ignore:Expected .* VR:UserWarning")  # pydicom, on broken VRs
def test_mutated_dicom_series_fail_with_a_volume_error_only(tmp_path):
    """The same for DICOM: pydicom converts element values when they are read, so a flipped byte
    can surface as NotImplementedError (unknown VR) or BytesLengthException deep in assembly."""
    rng = random.Random(18)
    seeds = [
        p.read_bytes() for p in write_series(tmp_path / "src", np.zeros((6, 5, 4), np.float32))
    ]
    for n in range(60):
        folder = tmp_path / f"w{n}"
        folder.mkdir()
        for k, raw in enumerate(seeds):
            data = bytearray(raw)
            for _ in range(rng.randint(0, 6)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            (folder / f"{k}.dcm").write_bytes(bytes(data))
        with contextlib.suppress(VolumeError):
            read_volume(folder, max_bytes=1 << 24, fill_missing=n % 2 == 1)
