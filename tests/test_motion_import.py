"""Motion files into tracks (lattice_core.motion, ``lattice track import``): the three layouts,
re-orthonormalisation and its report, resampling, every refusal naming its line, the size limits
in a measured process, and ops a long track is sent as."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from lattice_core.motion import (
    KEYFRAMES_PER_OP,
    PoseFileError,
    import_track,
    interpolate_poses,
    pose_matrices,
    read_pose_file,
    track_op,
    track_ops,
)
from lattice_core.motion.rigid import quaternions
from session.fields import MAX_KEYFRAMES
from session.ops import validate
from session.optypes.motion import MAX_SCENE_KEYFRAMES
from session.state import Track as SceneTrack
from session.timeline import track_pose
from tests.memory import MB, python_command, run_measured

PIVOT = np.array([0.0, 30.0, 80.0])  # a condyle-like hinge point, mm


def hinge_motion(count: int = 400, step: float = 0.001, t0: float = 0.001) -> np.ndarray:
    """(count, 4, 4) exact poses of an opening about an x axis through PIVOT plus a glide,
    and a little roll (so every axis moves): a jaw-like rigid motion, seeded-free."""
    t = t0 + step * np.arange(count)
    angle = 0.2 * np.sin(np.pi * (t - t0) / (step * count)) ** 2
    roll = 0.03 * np.sin(2 * np.pi * (t - t0) / (step * count))
    out = np.zeros((count, 4, 4))
    for k in range(count):
        ca, sa, cr, sr = (
            math.cos(angle[k]),
            math.sin(angle[k]),
            math.cos(roll[k]),
            math.sin(roll[k]),
        )
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
        r = rz @ rx
        out[k, :3, :3] = r
        out[k, :3, 3] = PIVOT - r @ PIVOT + [0.0, -3.0 * angle[k], 0.0]
        out[k, 3, 3] = 1.0
    return t, out


def write_raw(path, times, matrices, decimals: int | None = None) -> None:
    rows = np.concatenate([times[:, None], matrices.reshape(len(times), 16)], axis=1)
    fmt = "%.6f" + (f" %.{decimals}f" if decimals is not None else " %.17g") * 16
    np.savetxt(path, rows, fmt=fmt)


def test_raw_poses_reproduce_exactly_and_start_at_zero(tmp_path):
    times, matrices = hinge_motion()
    write_raw(tmp_path / "m.raw", times, matrices)
    series = read_pose_file(tmp_path / "m.raw")
    assert series.layout == "raw" and series.max_correction < 1e-12
    track = import_track(series)
    assert track.times[0] == 0.0 and track.report["time_offset"] == pytest.approx(0.001)
    assert np.all(np.diff(track.times) > 0)
    assert track.report["step"] == pytest.approx(0.001)
    assert np.allclose(np.linalg.norm(track.poses[:, 3:], axis=1), 1.0, atol=1e-15)
    assert np.all(track.poses[:, 3] >= 0)
    back = pose_matrices(track.times, track.poses, track.times)
    assert np.abs(back - matrices).max() < 1e-12


def test_two_decimal_rotations_are_reorthonormalised_and_reported(tmp_path):
    times, matrices = hinge_motion()
    write_raw(tmp_path / "m.raw", times, matrices, decimals=2)
    printed = np.loadtxt(tmp_path / "m.raw")[:, 1:].reshape(-1, 4, 4)[:, :3, :3]
    series = read_pose_file(tmp_path / "m.raw")
    rotations = series.rotations
    assert np.abs(rotations @ np.swapaxes(rotations, 1, 2) - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(rotations), 1.0)
    corrections = np.abs(rotations - printed).max(axis=(1, 2))
    assert series.max_correction == pytest.approx(corrections.max())
    assert 0.001 < series.max_correction <= 0.01  # two decimals: half a unit of 0.01 at most
    assert series.correction_line == int(np.argmax(corrections)) + 1
    gram = printed @ np.swapaxes(printed, 1, 2) - np.eye(3)
    assert series.max_orthonormality_error == pytest.approx(np.abs(gram).max())


def test_csv_layouts_give_the_same_track(tmp_path):
    times, matrices = hinge_motion(50)
    raw = tmp_path / "m.raw"
    write_raw(raw, times, matrices)
    entries = ",".join(f"m{i}{j}" for i in range(4) for j in range(4))
    rows = np.concatenate([times[:, None], matrices.reshape(-1, 16)], axis=1)
    np.savetxt(
        tmp_path / "m.csv", rows, fmt="%.17g", delimiter=",", header=f"t,{entries}", comments=""
    )
    q = quaternions(matrices[:, :3, :3])
    q[::3] *= -1.0  # either sign is the same rotation
    cols = {
        "qz": q[:, 3],
        "tx (mm)": matrices[:, 0, 3],
        "time": times,
        "qx": q[:, 1],
        "ty (mm)": matrices[:, 1, 3],
        "qw": q[:, 0],
        "tz (mm)": matrices[:, 2, 3],
        "qy": q[:, 2],
    }  # any order, units in the names
    table = np.stack(list(cols.values()), axis=1)
    np.savetxt(
        tmp_path / "q.csv",
        table,
        fmt="%.17g",
        delimiter=", ",
        header=", ".join(f'"{name}"' for name in cols),
        comments="",
    )
    tracks = [import_track(read_pose_file(tmp_path / name)) for name in ("m.raw", "m.csv", "q.csv")]
    assert [t.report["layout"] for t in tracks] == ["raw", "csv-matrix", "csv-quaternion"]
    for track in tracks[1:]:
        assert np.array_equal(track.times, tracks[0].times)
        assert np.abs(track.poses - tracks[0].poses).max() < 1e-12


def test_resampling_interpolates_as_playback_does(tmp_path):
    times, matrices = hinge_motion(802)
    write_raw(tmp_path / "m.raw", times, matrices)
    dense = import_track(read_pose_file(tmp_path / "m.raw"))
    sparse = import_track(read_pose_file(tmp_path / "m.raw"), resample=0.11)
    assert sparse.times.tolist() == [round(0.11 * k, 9) for k in range(8)]
    assert sparse.report["keyframes"] == 8 and sparse.report["resampled"] == 0.11
    assert sparse.report["duration"] == pytest.approx(0.77)
    track = SceneTrack("n", tuple(dense.times), tuple(map(tuple, dense.poses)))
    for t, pose in zip(sparse.times, sparse.poses, strict=True):
        want = track_pose(track, t)
        got = pose_matrices(np.array([0.0]), pose[None], np.array([0.0]))[0]
        assert np.abs(got - want).max() < 1e-12
    # the bulk interpolation is the playback's, keyframe by keyframe and in between
    at = np.linspace(-0.1, 0.9, 333)
    bulk = pose_matrices(dense.times, dense.poses, at)
    for k in range(0, len(at), 37):
        assert np.abs(bulk[k] - track_pose(track, at[k])).max() < 1e-12
    assert interpolate_poses(dense.times[:1], dense.poses[:1], at).shape == (333, 7)


def _lines(*rows: str) -> str:
    return "\n".join(rows) + "\n"


IDENTITY_ROW = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
GOOD = f"0.0 {IDENTITY_ROW}"
QHEAD = "t,tx,ty,tz,qw,qx,qy,qz"

# (id, file name, contents, line in the message, text in the message): every refusal of the
# reader in one table.
REFUSALS = [
    ("empty", "a.raw", "\n# nothing\n", None, "has no rows"),
    ("header-only", "a.csv", _lines(QHEAD), None, "a header and no rows"),
    ("five-columns", "a.raw", _lines("0 1 2 3 4"), 1, "5 columns; a pose file has 17"),
    ("displacements", "a.raw", _lines("0.001 0.0 0.1 0.2"), 1, "4 columns"),
    ("short-row", "a.raw", _lines(GOOD, f"0.1 {IDENTITY_ROW[:-2]}"), 2, "16 columns where"),
    ("long-row", "a.raw", _lines(GOOD, f"0.1 {IDENTITY_ROW} 7"), 2, "18 columns where"),
    ("word", "a.raw", _lines(GOOD, f"0.1 1 0 0 zero {IDENTITY_ROW[8:]}"), 2, "column 5 is 'zero'"),
    ("nan", "a.raw", _lines(GOOD, GOOD.replace("0.0 1", "0.1 nan", 1)), 2, "column 2 is nan"),
    ("inf-time", "a.raw", _lines(GOOD, f"inf {IDENTITY_ROW}"), 2, "column 1 is inf, not finite"),
    (
        "backwards",
        "a.raw",
        _lines(f"0.2 {IDENTITY_ROW}", f"0.1 {IDENTITY_ROW}"),
        2,
        "time 0.1 is not after 0.2 (line 1)",
    ),
    (
        "repeated-time",
        "a.raw",
        _lines(GOOD, "# gap", GOOD),
        3,
        "time 0.0 is not after 0.0 (line 1)",
    ),
    (
        "last-row",
        "a.raw",
        _lines(GOOD, f"0.1 {IDENTITY_ROW[:-8]} 0 0 1 1"),
        2,
        "last matrix row is [0.0, 0.0, 1.0, 1.0]",
    ),
    ("singular", "a.raw", _lines(f"0 1 0 0 0 1 0 0 0 0 0 0 0 {IDENTITY_ROW[-7:]}"), 1, "singular"),
    (
        "reflection",
        "a.raw",
        _lines(f"0 -1 0 0 0 0 1 0 0 0 0 1 0 {IDENTITY_ROW[-7:]}"),
        1,
        "a reflection (determinant -1)",
    ),
    (
        "scaled",
        "a.raw",
        _lines(GOOD, f"0.1 2 0 0 0 0 2 0 0 0 0 2 0 {IDENTITY_ROW[-7:]}"),
        2,
        "not rigid: |R Rᵀ − I| = 3",
    ),
    (
        "far",
        "a.raw",
        _lines(GOOD, f"0.1 1 0 0 2e6 0 1 0 0 0 0 1 0 {IDENTITY_ROW[-7:]}"),
        2,
        "beyond +-1e+06 mm",
    ),
    (
        "csv-short",
        "a.csv",
        _lines(QHEAD, "0,0,0,0,1,0,0,0", "1,0,0,0,1,0,0"),
        3,
        "7 columns where the file has 8",
    ),
    (
        "q-zero",
        "a.csv",
        _lines(QHEAD, "0,0,0,0,0,0,0,0"),
        2,
        "quaternion [0.0, 0.0, 0.0, 0.0] is zero",
    ),
    ("q-norm", "a.csv", _lines(QHEAD, "0,0,0,0,2,0,0,0"), 2, "norm 2: more than 0.05 from 1"),
    ("q-no-header", "a.csv", _lines("0,0,0,0,1,0,0,0"), 1, "8 columns without a header"),
    ("q-no-w", "a.csv", _lines("t,tx,ty,tz,qa,qx,qy,qz", "0,0,0,0,1,0,0,0"), 1, "no qw column"),
    (
        "q-no-translation",
        "a.csv",
        _lines("t,px,ty,tz,qw,qx,qy,qz", "0,0,0,0,1,0,0,0"),
        1,
        "no translation",
    ),
    ("q-twice", "a.csv", _lines("t,x,y,z,qw,qx,qy,t", "0,0,0,0,1,0,0,0"), 1, "no qz column"),
]


@pytest.mark.parametrize(
    ("name", "text", "line", "message"),
    [pytest.param(*row[1:], id=row[0]) for row in REFUSALS],
)
def test_refusals_name_the_line(tmp_path, name, text, line, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(PoseFileError) as caught:
        read_pose_file(path)
    assert caught.value.line == line
    assert message in str(caught.value)
    assert str(caught.value).startswith(f"{path}:{line}: " if line else f"{path}: ")


def test_track_bounds_are_refused(tmp_path):
    path = tmp_path / "m.raw"
    path.write_text(_lines(f"-5 {IDENTITY_ROW}", f"2e6 {IDENTITY_ROW}"))
    series = read_pose_file(path)
    with pytest.raises(ValueError, match=r"times run from -5.0 to 2000000.0 s"):
        import_track(series, keep_times=True)
    with pytest.raises(ValueError, match=r"gives 2000006 keyframes; a session holds at most"):
        import_track(series, resample=1.0)
    with pytest.raises(ValueError, match=r"resample=0.0 must be a step"):
        import_track(series, resample=0.0)
    with pytest.raises(ValueError, match=r"times run from 0.0 to 2000005.0 s"):
        import_track(series)


def test_the_budget_constants_agree_with_the_server():
    assert KEYFRAMES_PER_OP == MAX_KEYFRAMES
    from lattice_core.motion.track import MAX_TRACK_KEYFRAMES

    assert MAX_TRACK_KEYFRAMES == MAX_SCENE_KEYFRAMES


def test_a_long_track_is_one_add_and_extends_the_server_takes(tmp_path):
    times, matrices = hinge_motion(5003, step=0.0005)
    write_raw(tmp_path / "m.raw", times, matrices)
    track = import_track(read_pose_file(tmp_path / "m.raw"))
    assert track.report["ops"] == 3
    op = track_op(track, "jaw", "mandible")
    ops = track_ops(op)
    assert [o["type"] for o in ops] == ["track.add", "track.extend", "track.extend"]
    assert [len(o["times"]) for o in ops] == [2000, 2000, 1003]
    assert [t for o in ops for t in o["times"]] == op["times"]
    for o in ops:
        validate(o, stamped=False)
        assert len(msgpack.packb(o)) < 256 * 1024


def _lattice(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lattice_cli", *args], capture_output=True, text=True, **kw
    )


def test_cli_import_writes_the_op_and_reports(tmp_path):
    times, matrices = hinge_motion(100)
    write_raw(tmp_path / "jaw pose.raw", times, matrices, decimals=2)
    out = tmp_path / "track.json"
    done = _lattice(
        "track",
        "import",
        str(tmp_path / "jaw pose.raw"),
        "-o",
        str(out),
        "--node",
        "mandible",
        "--resample",
        "0.011",
        "--json",
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["keyframes"] == 10 and report["track"] == "jaw_pose"
    assert report["node"] == "mandible" and report["step"] == pytest.approx(0.011)
    assert 0 < report["max_orthonormal_correction"] < 0.01
    op = json.loads(out.read_text())
    assert validate(op, stamped=False)["times"][-1] == pytest.approx(0.099)
    text = _lattice("track", "import", str(tmp_path / "jaw pose.raw"), "-o", str(out))
    assert "100 keyframes over 0.099 s, every 0.001 s" in text.stdout
    assert "rotations re-orthonormalised" in text.stdout


def test_cli_refusals_exit_2_naming_the_line(tmp_path):
    bad = tmp_path / "bad.raw"
    bad.write_text(_lines(GOOD, f"0.1 {IDENTITY_ROW[:-2]}"))
    done = _lattice("track", "import", str(bad), "-o", str(tmp_path / "t.json"))
    assert done.returncode == 2
    assert done.stderr.strip() == f"lattice: error: {bad}:2: 16 columns where the file has 17"
    assert not (tmp_path / "t.json").exists()
    done = _lattice("track", "import", str(tmp_path / "missing.raw"), "-o", "t.json")
    assert done.returncode == 2 and "No such file or directory" in done.stderr


def _peak_of_import(path, *options) -> tuple:
    measured = run_measured(
        python_command(
            "lattice_cli", "track", "import", str(path), "-o", str(path) + ".json", *options
        ),
        timeout=120,
    )
    return measured.returncode, measured.stderr, measured.peak_rss


@pytest.mark.slow
def test_limits_refuse_before_reading_or_allocating(tmp_path):
    """A file over max_bytes is refused from its size (a sparse 4 GB file is never read), a file
    of more lines than max_rows before its rows are split; both cost what an import of a small
    file costs."""
    times, matrices = hinge_motion(50)
    write_raw(tmp_path / "small.raw", times, matrices)
    code, _, baseline = _peak_of_import(tmp_path / "small.raw")
    assert code == 0
    huge = tmp_path / "huge.raw"
    with open(huge, "wb") as handle:
        handle.truncate(4 << 30)
    code, err, peak = _peak_of_import(huge)
    assert code == 2 and f"the file has {4 << 30} bytes; the limit is" in err
    assert peak < baseline + 20 * MB
    lines = tmp_path / "lines.raw"
    lines.write_bytes(b"\n" * (40 << 20))  # 40 M empty lines in 40 MB: a list of them is GBs
    code, err, peak = _peak_of_import(lines)
    assert code == 2 and "more than 500000 lines" in err
    assert peak < baseline + 60 * MB  # the 40 MB read, nothing per line


def test_nearest_rotation_and_quaternions_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    from lattice_core.motion import nearest_rotation, rotation_matrices

    rng = np.random.default_rng(3)
    exact = Rotation.random(200, random_state=rng).as_matrix()
    half_turns = np.array([np.diag([1, -1, -1]), np.diag([-1, 1, -1]), np.diag([-1, -1, 1])])
    exact = np.concatenate([exact, half_turns, np.eye(3)[None]])
    fixed = nearest_rotation(exact + rng.normal(0, 0.004, exact.shape))
    assert np.allclose(fixed @ np.swapaxes(fixed, 1, 2), np.eye(3))
    assert np.allclose(np.linalg.det(fixed), 1.0) and np.abs(fixed - exact).max() < 0.02
    q = quaternions(fixed)
    xyzw = Rotation.from_matrix(fixed).as_quat()
    assert (q[:, 0] >= 0).all()
    assert np.allclose(np.abs(np.einsum("ij,ij->i", q, xyzw[:, [3, 0, 1, 2]])), 1.0)
    assert np.abs(rotation_matrices(q) - fixed).max() < 1e-14


def test_cli_plot_draws_the_paths_of_points_as_a_png(tmp_path):
    from PIL import Image

    times, matrices = hinge_motion(100)
    write_raw(tmp_path / "jaw.raw", times, matrices, decimals=2)
    track = tmp_path / "track.json"
    assert _lattice("track", "import", str(tmp_path / "jaw.raw"), "-o", str(track)).returncode == 0
    png = tmp_path / "paths.png"
    done = _lattice(
        "track", "plot", str(track), "-o", str(png), "--point", "incisor=0,-45,40",
        "--point", "condyle=50,30,80", "--anterior", "0,-1,0", "--up", "0,0,1",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "incisor, condyle" in done.stdout + done.stderr
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    height, width, _ = image.shape
    assert width > 2.5 * height  # the sagittal plane, the frontal plane, distance over time
    # Each point's path in its own colour (matplotlib's first two), in every panel.
    for colour in ((31, 119, 180), (255, 127, 14)):
        near = np.abs(image - colour).max(axis=2) < 40
        thirds = [near[:, k * width // 3 : (k + 1) * width // 3].sum() for k in range(3)]
        assert min(thirds) > 50, (colour, thirds)
    bad = _lattice("track", "plot", str(track), "-o", str(png), "--point", "incisor=0,0")
    assert bad.returncode == 2 and "--point" in bad.stderr
