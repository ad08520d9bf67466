"""The client's model and tessellation cache.

Models are fetched once per sha256 (over HTTP for a live session, from the recording for a
replay: the fetch function is the caller's) and tessellated locally at the client's level of
detail ``n`` (``lattice_core.round_mesh(mesh).tessellate(n)``) in a worker thread, cached per
(model, n) and per node for lattice edits; changing ``n`` re-tessellates without fetching.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

import numpy as np

from session.scene import Node

if TYPE_CHECKING:
    from lattice_core.mesh import LatticeMesh
    from lattice_core.surface import TriangleMesh

Fetch = Callable[[str], Awaitable[bytes]]


class ModelCache:
    """Decoded models by sha256 and their tessellations.

    Args:
        fetch: ``await fetch(sha256)`` returns a model's .lat bytes (raises what the transport
            raises; KeyError for a model that is not there).
    """

    def __init__(self, fetch: Fetch) -> None:
        self._fetch = fetch
        self._models: dict[str, LatticeMesh] = {}
        self._locks: dict[str, asyncio.Lock] = {}
        self._base: dict[tuple[str, int], TriangleMesh] = {}
        # node id -> (model, n, ids of the node's edit dicts, tessellation)
        self._nodes: dict[str, tuple[str, int, tuple[int, int, int], TriangleMesh]] = {}
        self.downloaded = 0
        self.tessellations = 0

    async def model(self, sha256: str) -> LatticeMesh:
        """The LatticeMesh of a model, fetched and decoded once per sha256 (decoded in a worker
        thread; CodecError for bytes that do not decode)."""
        mesh = self._models.get(sha256)
        if mesh is not None:
            return mesh
        async with self._locks.setdefault(sha256, asyncio.Lock()):
            mesh = self._models.get(sha256)
            if mesh is None:
                from lattice_core.codec import decode

                data = await self._fetch(sha256)
                self.downloaded += 1
                mesh = self._models[sha256] = await asyncio.to_thread(decode, data)
        return mesh

    async def tessellation(self, node: Node, node_id: str, n: int) -> TriangleMesh:
        """The TriangleMesh of ``node``'s model with its lattice edits at level ``n``."""
        base = await self.model(node.model)
        if not (node.vertices or node.vertex_weights or node.edge_weights):
            key = (node.model, n)
            tri = self._base.get(key)
            if tri is None:
                tri = self._base[key] = await asyncio.to_thread(_tessellate, base, n)
                self.tessellations += 1
            return tri
        # Scene values are immutable: the same edit dicts mean the same edits.
        edits = (id(node.vertices), id(node.vertex_weights), id(node.edge_weights))
        cached = self._nodes.get(node_id)
        if cached is not None and cached[:3] == (node.model, n, edits):
            return cached[3]
        tri = await asyncio.to_thread(_tessellate, edited_mesh(base, node), n)
        self.tessellations += 1
        self._nodes[node_id] = (node.model, n, edits, tri)
        return tri

    def forget(self, node_id: str) -> None:
        """Drop a node's edited tessellation (its lattice changed, or it was removed)."""
        self._nodes.pop(node_id, None)

    def forget_nodes(self) -> None:
        """Drop every node's edited tessellation (the mirror was replaced)."""
        self._nodes.clear()


def edited_mesh(base: LatticeMesh, node: Node) -> LatticeMesh:
    """The node's model with its lattice edits applied (vertex moves, weight overrides)."""
    mesh = base
    if node.vertices:
        vertices = np.array(base.vertices)
        idx = np.fromiter(node.vertices.keys(), dtype=np.int64, count=len(node.vertices))
        vertices[idx] = np.array(list(node.vertices.values()), dtype=np.float64)
        mesh = mesh.with_vertices(vertices)
    if node.vertex_weights or node.edge_weights:
        vw = np.array(mesh.vertex_weights)
        ew = np.array(mesh.edge_weights)
        if node.vertex_weights:
            vw[list(node.vertex_weights)] = list(node.vertex_weights.values())
        if node.edge_weights:
            ew[list(node.edge_weights)] = list(node.edge_weights.values())
        mesh = mesh.with_weights(vw, ew)
    return mesh


def _tessellate(mesh: LatticeMesh, n: int) -> TriangleMesh:
    from lattice_core import round_mesh

    return round_mesh(mesh).tessellate(n)
