"""Start-up time of the core: what a fresh process pays before it does anything useful.

    .venv/bin/python bench/startup.py [--runs 5]

Each row is a fresh Python process, run ``--runs`` times; the table gives the median wall time
and the median CPU time (user + system, from the child's rusage: on a busy machine it says
what the process itself cost when the wall time includes waiting for a core). Rows:

* ``import lattice_core``: target under 0.2 s (issue 19);
* ``lattice info`` on the spot control mesh (``../shared/data/meshes/spot_control_mesh.obj``,
  or a generated shape of the same size when the data is absent): target under 0.6 s;
* the first ``round_mesh(mesh).tessellate(8)`` in a fresh process (load, round, tessellate,
  numba's compiled kernels loaded from their cache): reported, no target;
* peers: the bare interpreter (``python -c pass``), ``import numpy``, and trimesh loading and
  summarising the same OBJ file (``trimesh.load``: a mesh library's "info"), measured in the
  same run; the last column is each row's median wall time over trimesh's.

Every command runs as an installed Python runs it: with its byte-code caches. The processes get
the environment without ``PYTHONDONTWRITEBYTECODE`` (a sandbox may set it, and every import then
compiles its source again: 0.7 s of the ``lattice info`` row here), and each command runs once
untimed first, which writes the caches and warms numba's and the OS's.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SPOT = ROOT.parent / "shared" / "data" / "meshes" / "spot_control_mesh.obj"
LATTICE = [sys.executable, "-m", "lattice_cli"]


def generated_obj(folder: Path) -> Path:
    """A bumpy quad torus of about the spot control mesh's size (2,900 faces), as OBJ text."""
    from lattice_testkit.shapes import torus

    mesh = torus(nu=58, nv=50)
    path = folder / "torus.obj"
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += ["f " + " ".join(str(i + 1) for i in face.tolist()) for face in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    return path


#: The benchmark's environment: byte-code caches written and used, as on a user's machine.
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def measure(command: list[str], runs: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``runs`` fresh processes running ``command`` (after one
    untimed run)."""
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=ROOT, env=ENV)
    walls, cpus = [], []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=ROOT, env=ENV)
        walls.append(time.perf_counter() - t0)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return statistics.median(walls), statistics.median(cpus)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="fresh processes per row")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        mesh = SPOT if SPOT.is_file() else generated_obj(Path(tmp))
        py = sys.executable
        tessellate = (
            "from lattice_core import load, round_mesh; "
            f"round_mesh(load({str(mesh)!r})).tessellate(8)"
        )
        # Once untimed: numba's on-disk cache and the OS file cache are warm for every row.
        subprocess.run([py, "-c", tessellate], check=True, cwd=ROOT, env=ENV)
        rows = [
            ("python -c pass (peer)", [py, "-c", "pass"], None),
            ("import numpy (peer)", [py, "-c", "import numpy"], None),
            ("import lattice_core", [py, "-c", "import lattice_core"], 0.2),
            (f"lattice info {mesh.name}", [*LATTICE, "info", str(mesh)], 0.6),
            (
                f"trimesh.load({mesh.name}) (peer)",
                [py, "-c", f"import trimesh; print(trimesh.load({str(mesh)!r}, process=False))"],
                None,
            ),
            (f"first round_mesh(...).tessellate(8), {mesh.name}", [py, "-c", tessellate], None),
        ]
        results = []
        for name, command, target in rows:
            wall, cpu = measure(command, args.runs)
            results.append((name, wall, cpu, target))
            print(f"{name}: {wall:.3f} s", file=sys.stderr)
    peer = next(wall for name, wall, _, _ in results if name.startswith("trimesh"))
    load1, load5, _ = os.getloadavg()
    print(
        f"\nmedian of {args.runs} fresh processes; load average {load1:.1f} (1 min), "
        f"{load5:.1f} (5 min) on {os.cpu_count()} cores\n"
    )
    print("| row | wall (s) | CPU (s) | target (s) | met | / trimesh.load |")
    print("|---|---|---|---|---|---|")
    for name, wall, cpu, target in results:
        met = "" if target is None else ("yes" if wall < target else "NO")
        goal = "" if target is None else f"< {target}"
        print(f"| {name} | {wall:.3f} | {cpu:.3f} | {goal} | {met} | {wall / peer:.2f} |")


if __name__ == "__main__":
    main()
