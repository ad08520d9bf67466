"""``lattice view URL [--screenshot out.png]``: a pyvista window on a live session.

The viewer is a :class:`clients.client.SessionClient` plus a renderer. Each node is its model
tessellated locally at ``--n`` with its lattice edits, placed by its world matrix (parents,
transform, and the tracks' poses at the shared playback position in server time, using the
clock offset measured by ping). Annotations are labels at their surface anchors, incisions are
polylines through theirs. The volumes' shown slice planes are their images (clients.slices) on
quads at their world position.

``--screenshot`` connects, renders one frame offscreen and writes the PNG. Without it, an
interactive window follows the session until it is closed (the client runs on a background
thread's event loop; the window polls the mirror at 30 Hz).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import SessionClient
from clients.models import edited_mesh
from clients.slices import ShownSlice, SliceFetcher
from session.scene import Scene
from session.timeline import node_matrix

FRAME_INTERVAL = 1.0 / 30.0


def add_view(parser: argparse.ArgumentParser) -> None:
    """show a live session in a pyvista window"""
    parser.add_argument("url", help="join link (http://HOST:PORT/join#token=...) or server URL")
    parser.add_argument("--token", help="join token, if the URL has none")
    parser.add_argument("--screenshot", metavar="PNG", help="render once offscreen and exit")
    parser.add_argument("--n", type=int, default=8, help="tessellation level (default 8)")
    parser.add_argument("--size", default="1024x768", help="window size WxH (default 1024x768)")
    parser.set_defaults(func=run_view)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size={text!r} is not WxH") from None
    if w < 16 or h < 16:
        raise SystemExit(f"--size={text!r} is too small")
    return w, h


def run_view(args: argparse.Namespace) -> int:
    size = _size(args.size)
    if args.screenshot:
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        path = asyncio.run(
            screenshot(args.url, args.screenshot, token=args.token, n=args.n, size=size)
        )
        print(f"lattice view: wrote {path}")
        return 0
    return _interactive(args.url, args.token, args.n, size)


class SceneView:
    """pyvista actors for a scene; :meth:`update` brings them in line with a new scene."""

    def __init__(self, plotter) -> None:
        self.plotter = plotter
        self._nodes: dict[str, tuple[Any, Any]] = {}  # id -> (TriangleMesh, pyvista actor)
        self._overlay: list = []
        self._overlay_key: tuple | None = None
        self._slices: dict[tuple[str, str], tuple[str, Any]] = {}  # -> (url, actor)

    def update(
        self,
        scene: Scene,
        meshes: dict,
        bases: dict,
        server_time: float,
        slices: Sequence[ShownSlice] = (),
    ) -> None:
        """Sync actors: ``meshes`` node id -> TriangleMesh, ``bases`` node id -> edited
        LatticeMesh (for anchors), ``slices`` the shown planes with their pixels."""
        import pyvista as pv

        self._update_slices(slices)

        for node_id in list(self._nodes):
            if node_id not in scene.nodes:
                self.plotter.remove_actor(self._nodes.pop(node_id)[1])
        for node_id, node in sorted(scene.nodes.items()):
            tri = meshes.get(node_id)
            if tri is None:
                continue
            held = self._nodes.get(node_id)
            if held is None or held[0] is not tri:
                if held is not None:
                    self.plotter.remove_actor(held[1])
                faces = np.hstack([np.full((len(tri.faces), 1), 3), tri.faces]).ravel()
                poly = pv.PolyData(np.asarray(tri.vertices), faces)
                poly.point_data.active_normals = np.asarray(tri.normals)
                actor = self.plotter.add_mesh(
                    poly,
                    color=node.color,
                    smooth_shading=True,
                    specular=0.3,
                    name=f"node:{node_id}",
                )
                self._nodes[node_id] = (tri, actor)
            actor = self._nodes[node_id][1]
            actor.user_matrix = node_matrix(scene, node_id, server_time)
            actor.visibility = node.visible
            actor.prop.opacity = node.opacity
            actor.prop.color = node.color
        key = (id(scene.annotations), id(scene.incisions), id(scene.nodes), len(meshes))
        if key != self._overlay_key:
            self._overlay_key = key
            self._draw_overlay(scene, bases, server_time)

    def _update_slices(self, slices) -> None:
        """One textured quad per shown plane; a plane whose image changed gets a new one."""
        import pyvista as pv

        wanted = {(s.volume, s.axis): s for s in slices if s.pixels is not None}
        for key in list(self._slices):
            if key not in wanted or wanted[key].url != self._slices[key][0]:
                self.plotter.remove_actor(self._slices.pop(key)[1])
        for key, shown in wanted.items():
            if key in self._slices:
                continue
            quad = pv.PolyData(np.asarray(shown.corners), np.array([4, 0, 1, 2, 3]))
            # The image's top-left pixel is corner 0; texture rows run bottom-up.
            quad.active_texture_coordinates = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)
            rgb = np.repeat(shown.pixels[::-1, :, None], 3, axis=2)
            texture = pv.Texture(np.ascontiguousarray(rgb))
            actor = self.plotter.add_mesh(
                quad, texture=texture, lighting=False, name=f"slice:{key[0]}:{key[1]}"
            )
            self._slices[key] = (shown.url, actor)

    def _draw_overlay(self, scene: Scene, bases: dict, server_time: float) -> None:
        import pyvista as pv

        from lattice_core import round_mesh

        for actor in self._overlay:
            self.plotter.remove_actor(actor)
        self._overlay = []
        points, labels = [], []
        for ann in scene.annotations.values():
            node_id, patch, u, v = ann.anchor
            if node_id in bases:
                p, _ = round_mesh(bases[node_id]).evaluate([patch], [u], [v])
                points.append(_world(scene, node_id, p, server_time)[0])
                labels.append(ann.text[:60])
        if points:
            self._overlay.append(
                self.plotter.add_point_labels(
                    np.array(points), labels, point_size=8, font_size=14, shape_opacity=0.6
                )
            )
        for inc in scene.incisions.values():
            if inc.node not in bases:
                continue
            patches, us, vs = (np.array(c) for c in zip(*inc.points, strict=True))
            p, _ = round_mesh(bases[inc.node]).evaluate(patches, us, vs)
            world = _world(scene, inc.node, p, server_time)
            if inc.closed:
                world = np.vstack([world, world[:1]])
            self._overlay.append(
                self.plotter.add_mesh(pv.lines_from_points(world), color="red", line_width=4)
            )


def _world(scene: Scene, node_id: str, points: np.ndarray, server_time: float) -> np.ndarray:
    m = node_matrix(scene, node_id, server_time)
    return points @ m[:3, :3].T + m[:3, 3]


async def _gather(client: SessionClient) -> tuple[dict, dict]:
    meshes, bases = {}, {}
    for node_id, node in client.scene.nodes.items():
        meshes[node_id] = await client.tessellation(node_id)
        bases[node_id] = edited_mesh(await client.model(node.model), node)
    return meshes, bases


async def screenshot(
    url: str,
    out: str | os.PathLike,
    *,
    token: str | None = None,
    n: int = 8,
    size: tuple[int, int] = (1024, 768),
) -> Path:
    """Join, render the scene once offscreen at the current server time, write a PNG."""
    import pyvista as pv

    client = SessionClient(url, token, n=n, reconnect=False)
    try:
        await client.connect()
        await client.sync_clock()
        meshes, bases = await _gather(client)
        slices = await SliceFetcher(client).fetch(client.scene)
        plotter = pv.Plotter(off_screen=True, window_size=list(size))
        plotter.set_background("#20242c")
        view = SceneView(plotter)
        view.update(client.scene, meshes, bases, client.server_now(), slices)
        plotter.view_isometric()
        plotter.reset_camera()
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        plotter.screenshot(str(path))
        plotter.close()
        return path
    finally:
        await client.close()


def _interactive(url: str, token: str | None, n: int, size: tuple[int, int]) -> int:
    import pyvista as pv

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="lattice-view-client", daemon=True)
    thread.start()
    client = SessionClient(url, token, n=n)

    def call(coro, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, loop).result(timeout)

    call(client.connect())
    call(client.sync_clock())
    plotter = pv.Plotter(window_size=list(size), title=f"lattice view: {client.session}")
    plotter.set_background("#20242c")
    view = SceneView(plotter)
    fetcher = SliceFetcher(client)
    meshes, bases = call(_gather(client))
    slices = call(fetcher.fetch(client.scene))
    view.update(client.scene, meshes, bases, client.server_now(), slices)
    plotter.show(interactive_update=True, auto_close=False)
    seen = client.scene
    try:
        while plotter.render_window is not None and not plotter._closed:
            scene = client.scene  # an immutable value: safe to read from this thread
            if scene is not seen:
                meshes, bases = call(_gather(client))
                slices = call(fetcher.fetch(scene))
                seen = scene
            view.update(scene, meshes, bases, client.server_now(), slices)
            plotter.update()
            time.sleep(FRAME_INTERVAL)
    finally:
        call(client.close())
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
    return 0
