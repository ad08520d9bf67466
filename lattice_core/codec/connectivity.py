"""Polygon connectivity: a region-growing traversal shared by encoder and decoder.

The decoder grows the mesh face by face from a stack of *gates* (half-edges of decoded faces;
a new face pushes its corners last to first, so the edge after the gate is popped first: a
depth-first spiral as in Edgebreaker). Popping a gate whose far side is still undecoded costs
one symbol: "boundary", or the size k of the face across it. That face starts with the gate's
two vertices; each further corner is one of

- ``N``: a new vertex (ids are handed out in order of first appearance),
- ``P``: the vertex x of the most recent open border half-edge x -> (previous corner), i.e. the
  face is glued to the decoded region along that edge,
- ``S``: the vertex y of the most recent open border half-edge (first corner) -> y,
- ``X``: any decoded vertex, by explicit reference.

The encoder runs the very same state machine (:func:`traverse`) and, at every symbol, looks at
the real mesh to say which symbol reproduces it; rules that guess badly cost bits, never
correctness. The traversal also fixes the canonical numbering: vertices by first appearance,
faces in decoding order, each face rotated to start at its gate. The format is specified in
docs/format.md ("Connectivity").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lattice_core.codec.errors import MAX_CORNERS, MAX_FACE_SIZE
from lattice_core.codec.rangecoder import PROB_INIT, RangeDecoder, RangeEncoder, UIntModel
from lattice_core.topology import Topology

SYM_N, SYM_P, SYM_S, SYM_X = 0, 1, 2, 3
_SIZE_TREE_LEAVES = 8  # face sizes 3..9 coded in the tree, 10+ escape (leaf 7)


def _size_class(k: int) -> int:
    return 0 if k == 3 else 1 if k == 4 else 2


class _Models:
    """Adaptive probabilities of the connectivity symbols (docs/format.md lists the contexts)."""

    def __init__(self) -> None:
        self.boundary = [PROB_INIT] * 2
        # Size tree per context: 0..2 = class of the previous face, 3 = first face of a component.
        self.size = [[PROB_INIT] * _SIZE_TREE_LEAVES for _ in range(4)]
        self.size_escape = UIntModel(8)
        self.is_new = [PROB_INIT] * 12
        self.is_p = [PROB_INIT] * 12
        self.is_s = [PROB_INIT] * 12
        self.ref = UIntModel(21)


def _encode_size(enc: RangeEncoder, m: _Models, ctx: int, k: int) -> None:
    leaf = min(k - 3, _SIZE_TREE_LEAVES - 1)
    probs, node = m.size[ctx], 1
    for shift in (2, 1, 0):
        bit = (leaf >> shift) & 1
        enc.bit(probs, node, bit)
        node = node * 2 + bit
    if leaf == _SIZE_TREE_LEAVES - 1:
        m.size_escape.encode(enc, k - 3 - leaf)


def _decode_size(dec: RangeDecoder, m: _Models, ctx: int) -> int:
    probs, node = m.size[ctx], 1
    for _ in range(3):
        node = node * 2 + dec.bit(probs, node)
    leaf = node - _SIZE_TREE_LEAVES
    if leaf == _SIZE_TREE_LEAVES - 1:
        return 3 + leaf + m.size_escape.decode(dec)
    return 3 + leaf


def _symbol_context(k: int, i: int, last_symbol: int) -> int:
    return (_size_class(k) * 2 + int(i == k - 1)) * 2 + int(last_symbol == SYM_N)


class SymbolIO(Protocol):
    """What :func:`traverse` asks at each step; the encoder answers from the mesh, the decoder
    from the stream. Every method returns the value coded."""

    def start_face(self, ctx: int) -> int: ...

    def gate(self, g: int, j: int, boundary_ctx: int, size_ctx: int) -> int: ...

    def corner(
        self, i: int, candidates: tuple[int, int], ctx: int, n_decoded: int
    ) -> tuple[int, int]: ...


@dataclass
class Traversal:
    """The decoded connectivity in canonical order, plus what geometry prediction needs.

    faces: canonical faces (lists of vertex ids) in decoding order.
    gate_of: per face, (g, j) = decoded face and corner of the gate it was reached through, or
        None for the first face of a component.
    birth: per vertex id, (face, corner) where the vertex first appeared.
    """

    faces: list[list[int]] = field(default_factory=list)
    gate_of: list[tuple[int, int] | None] = field(default_factory=list)
    birth: list[tuple[int, int]] = field(default_factory=list)


class _Fail(Protocol):
    def __call__(self, reason: str) -> Exception: ...


def traverse(io: SymbolIO, n_vertices: int, n_faces: int, fail: _Fail) -> Traversal:
    """Run the traversal state machine until ``n_faces`` faces exist.

    Raises (through ``fail``) when the symbols describe something impossible: more than
    ``n_vertices`` vertices, a repeated vertex in a face, a directed edge used twice, a reference
    to a missing candidate, or too many corners.
    """
    out = Traversal()
    faces = out.faces
    # Directed edges u -> v as the integer u * n_vertices + v (half the memory of tuples).
    half_edges: set[int] = set()
    closed: set[int] = set()
    open_in: dict[int, list[int]] = {}
    open_out: dict[int, list[int]] = {}
    stack: list[tuple[int, int]] = []
    n_corners = 0
    last_boundary = 0
    last_size_class = 0
    last_symbol = SYM_N

    def new_vertex(face_id: int, corner: int) -> int:
        vid = len(out.birth)
        if vid >= n_vertices:
            raise fail(f"a new vertex would exceed vertex_count={n_vertices}")
        out.birth.append((face_id, corner))
        return vid

    def add_face(face: list[int], gate: tuple[int, int] | None) -> None:
        nonlocal n_corners
        k = len(face)
        if len(set(face)) != k:
            raise fail(f"face {len(faces)} {face} repeats a vertex")
        edges = [(face[c], face[(c + 1) % k]) for c in range(k)]
        for u, v in edges:
            if u * n_vertices + v in half_edges:
                raise fail(f"face {len(faces)} reuses directed edge {u} -> {v}")
            if v * n_vertices + u in closed:
                raise fail(f"face {len(faces)} is glued to boundary edge {v} -> {u}")
        n_corners += k
        if n_corners > MAX_CORNERS:
            raise fail(f"more than {MAX_CORNERS} face corners")
        fid = len(faces)
        for u, v in edges:
            half_edges.add(u * n_vertices + v)
            if v * n_vertices + u in half_edges:
                open_out[v].remove(u)
                open_in[u].remove(v)
            else:
                open_out.setdefault(u, []).append(v)
                open_in.setdefault(v, []).append(u)
        faces.append(face)
        out.gate_of.append(gate)
        stack.extend((fid, c) for c in range(k - 1, -1, -1))

    while len(faces) < n_faces:
        if not stack:
            k = io.start_face(3)
            fid = len(faces)
            add_face([new_vertex(fid, c) for c in range(k)], None)
            last_size_class = _size_class(k)
            continue
        g, j = stack.pop()
        gate_face = faces[g]
        u, v = gate_face[j], gate_face[(j + 1) % len(gate_face)]
        if v * n_vertices + u in half_edges or u * n_vertices + v in closed:
            continue
        k = io.gate(g, j, last_boundary, last_size_class)
        if k == 0:
            closed.add(u * n_vertices + v)
            open_out[u].remove(v)
            open_in[v].remove(u)
            last_boundary = 1
            continue
        last_boundary = 0
        last_size_class = _size_class(k)
        fid = len(faces)
        face = [v, u]
        for i in range(2, k):
            into = open_in.get(face[i - 1])
            out_of = open_out.get(v)
            candidates = (into[-1] if into else -1, out_of[-1] if out_of else -1)
            symbol, ref = io.corner(
                i, candidates, _symbol_context(k, i, last_symbol), len(out.birth)
            )
            last_symbol = symbol
            if symbol == SYM_N:
                face.append(new_vertex(fid, i))
            elif symbol == SYM_X:
                face.append(ref)
            else:
                vid = candidates[symbol - SYM_P]
                if vid < 0:
                    raise fail(
                        f"face {fid} corner {i}: symbol {'PS'[symbol - SYM_P]} has no candidate"
                    )
                face.append(vid)
        add_face(face, (g, j))
    if len(out.birth) != n_vertices:
        raise fail(f"connectivity uses {len(out.birth)} vertices, header says {n_vertices}")
    return out


class EncoderIO:
    """Answers :func:`traverse` from a Topology and codes each answer."""

    def __init__(self, enc: RangeEncoder, topology: Topology) -> None:
        self.enc = enc
        self.m = _Models()
        self.topo = topology
        self.visited = np.zeros(topology.n_faces, dtype=bool)
        self.next_start = 0
        self.canon = np.full(topology.n_vertices, -1, dtype=np.int64)
        self.vertex_order: list[int] = []
        self.face_order: list[int] = []
        self.rotation: list[int] = []
        self.face_corners: list[np.ndarray] = []  # original vertices of each decoded face
        self._current: np.ndarray | None = None

    def _begin_face(self, orig_face: int, rotation: int) -> int:
        t = self.topo
        a, b = t.offsets[orig_face], t.offsets[orig_face + 1]
        corners = np.roll(t.indices[a:b], -rotation)
        self.visited[orig_face] = True
        self.face_order.append(orig_face)
        self.rotation.append(rotation)
        self.face_corners.append(corners)
        self._current = corners
        return b - a

    def _number(self, vertex: int) -> None:
        self.canon[vertex] = len(self.vertex_order)
        self.vertex_order.append(int(vertex))

    def start_face(self, ctx: int) -> int:
        while self.visited[self.next_start]:
            self.next_start += 1
        k = int(self._begin_face(self.next_start, 0))
        _encode_size(self.enc, self.m, ctx, k)
        corners = self._current
        assert corners is not None  # set by _begin_face
        for vertex in corners:
            self._number(vertex)
        return k

    def gate(self, g: int, j: int, boundary_ctx: int, size_ctx: int) -> int:
        t = self.topo
        orig_g = self.face_order[g]
        h = t.offsets[orig_g] + (self.rotation[g] + j) % (t.offsets[orig_g + 1] - t.offsets[orig_g])
        twin = t.he_twin[h]
        self.enc.bit(self.m.boundary, boundary_ctx, int(twin < 0))
        if twin < 0:
            return 0
        k = int(self._begin_face(int(t.he_face[twin]), int(t.he_corner[twin])))
        _encode_size(self.enc, self.m, size_ctx, k)
        return k

    def corner(
        self, i: int, candidates: tuple[int, int], ctx: int, n_decoded: int
    ) -> tuple[int, int]:
        corners = self._current
        assert corners is not None  # set by _begin_face
        vertex = corners[i]
        vid = int(self.canon[vertex])
        m, enc = self.m, self.enc
        if vid < 0:
            enc.bit(m.is_new, ctx, 0)
            self._number(vertex)
            return SYM_N, -1
        enc.bit(m.is_new, ctx, 1)
        if vid == candidates[0]:
            enc.bit(m.is_p, ctx, 0)
            return SYM_P, -1
        enc.bit(m.is_p, ctx, 1)
        if vid == candidates[1]:
            enc.bit(m.is_s, ctx, 0)
            return SYM_S, -1
        enc.bit(m.is_s, ctx, 1)
        m.ref.encode(enc, n_decoded - 1 - vid)
        return SYM_X, vid


class DecoderIO:
    """Reads the answers to :func:`traverse` from the range decoder."""

    def __init__(self, dec: RangeDecoder, fail: _Fail) -> None:
        self.dec = dec
        self.m = _Models()
        self.fail = fail

    def _size(self, ctx: int) -> int:
        k = _decode_size(self.dec, self.m, ctx)
        if k > MAX_FACE_SIZE:
            raise self.fail(f"face size {k} exceeds limit {MAX_FACE_SIZE}")
        return k

    def start_face(self, ctx: int) -> int:
        return self._size(ctx)

    def gate(self, g: int, j: int, boundary_ctx: int, size_ctx: int) -> int:
        if self.dec.bit(self.m.boundary, boundary_ctx):
            return 0
        return self._size(size_ctx)

    def corner(
        self, i: int, candidates: tuple[int, int], ctx: int, n_decoded: int
    ) -> tuple[int, int]:
        m, dec = self.m, self.dec
        if not dec.bit(m.is_new, ctx):
            return SYM_N, -1
        if not dec.bit(m.is_p, ctx):
            return SYM_P, -1
        if not dec.bit(m.is_s, ctx):
            return SYM_S, -1
        delta = m.ref.decode(dec)
        if delta >= n_decoded:
            raise self.fail(f"vertex reference {n_decoded - 1 - delta} is negative")
        return SYM_X, n_decoded - 1 - delta
