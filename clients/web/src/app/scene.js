// The session scene and the pure function that applies one stamped op: a port of
// session/scene.py. DOM-free; tested in Node against hashes the Python server computes.
//
// The client applies the server's sequenced records to its copy and compares the canonical
// hash (sha256 of the canonical msgpack encoding, docs/protocol.md) with the server's, so any
// divergence is detected. Records come from the server, already validated and applied there;
// `applyOp` still refuses ops that do not fit (unknown node, duplicate id) without changing
// anything, as the Python handlers do.

import { sha256Hex } from "./sha256.js";

export const SCENE_VERSION = 1;
const CHAT_KEEP = 200;
const MAX_LEAD = 60.0;

/**
 * @typedef {[boolean, number, number, number]} Segment playing, position, rate, anchor
 * @typedef {{n_vertices: number, n_edges: number, n_patches: number}} ModelInfo
 * @typedef {object} SceneNode
 * @property {string} model
 * @property {string} name
 * @property {number[]} transform row-major 4x4
 * @property {number} opacity
 * @property {boolean} visible
 * @property {number[]} color
 * @property {string | null} parent
 * @property {Map<number, number[]>} vertices   lattice vertex overrides
 * @property {Map<number, number>} vertexWeights
 * @property {Map<number, number>} edgeWeights
 * @property {boolean} locked  clicks pass through it (node.lock)
 * @typedef {{node: string, times: number[], poses: number[][]}} Track
 * @typedef {[string, number, number, number]} Anchor  node, patch, u, v
 * @typedef {object} Annotation  a note pinned at `anchor`, or a measurement (kind distance:
 *   anchor to anchors[0]; angle: at anchors[0] between anchor and anchors[1])
 * @property {Anchor} anchor
 * @property {string} text
 * @property {string} by
 * @property {number} created
 * @property {number} edited
 * @property {"note" | "distance" | "angle"} kind
 * @property {Anchor[]} anchors
 * @typedef {{node: string, points: [number, number, number][], closed: boolean, by: string, created: number}} Incision
 * @typedef {{by: string, text: string, ts: number}} ChatMessage
 * @typedef {{name: string, role: string, online: boolean, kicked: boolean}} Participant
 * @typedef {object} Scene
 * @property {Map<string, ModelInfo>} models
 * @property {Map<string, SceneNode>} nodes
 * @property {Map<string, Track>} tracks
 * @property {{current: Segment, previous: Segment | null, loop: boolean}} playback
 * @property {Map<string, Annotation>} annotations
 * @property {Map<string, Incision>} incisions
 * @property {ChatMessage[]} chat
 * @property {number} chatTotal
 * @property {Map<string, Participant>} participants
 * @property {Map<string, any>} parts  registered parts (scene state of later op types), by
 *   wire key; a part is absent while empty
 * @typedef {object} ScenePart  a piece of scene state beyond the core fields (registerPart)
 * @property {string} key  its key in the canonical encoding
 * @property {Record<string, (scene: Scene, op: any) => void>} handlers  its op types
 * @property {(value: any) => any} toWire  value -> canonical structure (F64 for floats)
 * @property {(wire: any) => any} fromWire  decoded wire structure -> value
 * @property {(scene: Scene, node: string) => void} [dropNode]  remove what the part anchors on
 *   a node (node.remove calls it, as session/state.py parts_without_node does)
 */

/** Annotation kind -> how many anchors it has besides `anchor` (session/optypes/marks.py). */
export const ANNOTATION_KINDS = { note: 0, distance: 1, angle: 2 };

/** An op that does not fit the scene; nothing was changed. */
export class OpRejected extends Error {
  /**
   * @param {string} code
   * @param {string} message
   */
  constructor(code, message) {
    super(`${code}: ${message}`);
    this.name = "OpRejected";
    this.code = code;
  }
}

/** @returns {Scene} */
export function emptyScene() {
  return {
    models: new Map(),
    nodes: new Map(),
    tracks: new Map(),
    playback: { current: [false, 0.0, 1.0, 0.0], previous: null, loop: false },
    annotations: new Map(),
    incisions: new Map(),
    chat: [],
    chatTotal: 0,
    participants: new Map(),
    parts: new Map(),
  };
}

// -- apply ----------------------------------------------------------------------------------

/**
 * @param {Scene} scene
 * @param {string} id
 * @param {string} [field]
 */
function nodeOf(scene, id, field = "node") {
  const node = scene.nodes.get(id);
  if (!node) throw new OpRejected("not_found", `${field}=${JSON.stringify(id)} is not a node of the scene`);
  return node;
}

/**
 * @param {Scene} scene
 * @param {string} id
 * @param {number} patch
 */
function checkPatch(scene, id, patch) {
  const node = nodeOf(scene, id, "anchor");
  const count = /** @type {ModelInfo} */ (scene.models.get(node.model)).n_patches;
  if (patch >= count) {
    throw new OpRejected("out_of_range", `patch=${patch} is outside 0..${count - 1} for node ${id}`);
  }
}

/**
 * Playback segment in effect at server time t.
 * @param {Scene["playback"]} pb
 * @param {number} t
 */
export function segmentAt(pb, t) {
  return t >= pb.current[3] || pb.previous === null ? pb.current : pb.previous;
}

/**
 * Raw timeline position at server time t (not wrapped or clamped).
 * @param {Scene["playback"]} pb
 * @param {number} t
 */
export function rawPosition(pb, t) {
  const [playing, position, rate, anchor] = segmentAt(pb, t);
  return playing ? position + rate * Math.max(0.0, t - anchor) : position;
}

/**
 * @param {Scene} scene
 * @param {any} op
 * @param {boolean | null} playing
 * @param {number | null} position
 * @param {number | null} rate
 */
function schedule(scene, op, playing, position, rate) {
  const at = op.at;
  if (!(op.ts <= at && at <= op.ts + MAX_LEAD)) {
    throw new OpRejected("out_of_range", `at=${at} is outside [ts, ts + ${MAX_LEAD}]`);
  }
  const pb = scene.playback;
  const before = segmentAt(pb, at);
  // The timeline position at `at`: clamped to the tracks' end, or wrapped when looping.
  const here = playbackPosition(scene, at);
  const newest = pb.current;
  /** @type {Segment} */
  const segment = [
    playing ?? newest[0],
    position ?? here,
    rate ?? newest[2],
    at,
  ];
  scene.playback = { current: segment, previous: before, loop: op.loop ?? pb.loop };
}

/**
 * @param {Scene} scene
 * @param {string} id
 */
function participantOf(scene, id) {
  const person = scene.participants.get(id);
  if (!person) throw new OpRejected("not_found", `participant=${id} has never joined this session`);
  return person;
}

/** @type {Record<string, (scene: Scene, op: any) => void>} */
const HANDLERS = {
  "node.add"(scene, op) {
    if (scene.nodes.has(op.node)) throw new OpRejected("exists", `node=${op.node} already exists`);
    if (op.parent !== null) nodeOf(scene, op.parent, "parent");
    const info = op.model_info;
    const known = scene.models.get(op.model);
    if (known && (known.n_vertices !== info.n_vertices || known.n_edges !== info.n_edges ||
      known.n_patches !== info.n_patches)) {
      throw new OpRejected("conflict", "model_info differs from the registered one for this model");
    }
    if (!known) {
      scene.models.set(op.model, {
        n_vertices: info.n_vertices,
        n_edges: info.n_edges,
        n_patches: info.n_patches,
      });
    }
    scene.nodes.set(op.node, {
      model: op.model,
      name: op.name,
      transform: [...op.transform],
      opacity: op.opacity,
      visible: op.visible,
      color: [...op.color],
      parent: op.parent,
      vertices: new Map(),
      vertexWeights: new Map(),
      edgeWeights: new Map(),
      locked: false,
    });
  },
  "node.remove"(scene, op) {
    nodeOf(scene, op.node);
    const children = [...scene.nodes].filter(([, n]) => n.parent === op.node).map(([k]) => k);
    if (children.length) {
      throw new OpRejected("conflict", `node=${op.node} has children ${children.sort()}`);
    }
    scene.nodes.delete(op.node);
    // Everything anchored on the node goes with it, so no anchor ever dangles.
    for (const [k, t] of scene.tracks) if (t.node === op.node) scene.tracks.delete(k);
    for (const [k, a] of scene.annotations) {
      if (a.anchor[0] === op.node || a.anchors.some((b) => b[0] === op.node)) scene.annotations.delete(k);
    }
    for (const [k, i] of scene.incisions) if (i.node === op.node) scene.incisions.delete(k);
    for (const [key, part] of PARTS) if (part.dropNode && scene.parts.has(key)) part.dropNode(scene, op.node);
  },
  "node.transform"(scene, op) {
    nodeOf(scene, op.node).transform = [...op.transform];
  },
  "node.opacity"(scene, op) {
    nodeOf(scene, op.node).opacity = op.opacity;
  },
  "node.visibility"(scene, op) {
    nodeOf(scene, op.node).visible = op.visible;
  },
  "node.color"(scene, op) {
    nodeOf(scene, op.node).color = [...op.color];
  },
  "node.lock"(scene, op) {
    nodeOf(scene, op.node).locked = op.locked;
  },
  "lattice.move"(scene, op) {
    const node = nodeOf(scene, op.node);
    checkIndices(op.indices, /** @type {ModelInfo} */ (scene.models.get(node.model)).n_vertices);
    op.indices.forEach((/** @type {number} */ i, /** @type {number} */ k) =>
      node.vertices.set(i, [...op.positions[k]]));
  },
  "lattice.weights"(scene, op) {
    const node = nodeOf(scene, op.node);
    const info = /** @type {ModelInfo} */ (scene.models.get(node.model));
    const vertex = op.target === "vertex";
    checkIndices(op.indices, vertex ? info.n_vertices : info.n_edges);
    const map = vertex ? node.vertexWeights : node.edgeWeights;
    op.indices.forEach((/** @type {number} */ i, /** @type {number} */ k) => map.set(i, op.weights[k]));
  },
  "track.add"(scene, op) {
    if (scene.tracks.has(op.track)) throw new OpRejected("exists", `track=${op.track} already exists`);
    nodeOf(scene, op.node);
    scene.tracks.set(op.track, {
      node: op.node,
      times: [...op.times],
      poses: op.poses.map((/** @type {number[]} */ p) => [...p]),
    });
  },
  "track.remove"(scene, op) {
    if (!scene.tracks.delete(op.track)) throw new OpRejected("not_found", `track=${op.track}`);
  },
  "playback.play"(scene, op) {
    schedule(scene, op, true, null, null);
  },
  "playback.pause"(scene, op) {
    schedule(scene, op, false, null, null);
  },
  "playback.seek"(scene, op) {
    schedule(scene, op, null, op.position, null);
  },
  "playback.rate"(scene, op) {
    schedule(scene, op, null, null, op.rate);
  },
  "annotation.add"(scene, op) {
    if (scene.annotations.has(op.annotation)) {
      throw new OpRejected("exists", `annotation=${op.annotation} already exists`);
    }
    checkPatch(scene, op.anchor[0], op.anchor[1]);
    /** @type {Anchor[]} */
    const anchors = (op.anchors ?? []).map((/** @type {Anchor} */ a) => [...a]);
    for (const a of anchors) checkPatch(scene, a[0], a[1]);
    scene.annotations.set(op.annotation, {
      anchor: /** @type {Anchor} */ ([...op.anchor]),
      text: op.text,
      by: op.by,
      created: op.ts,
      edited: op.ts,
      kind: op.kind ?? "note",
      anchors,
    });
  },
  "annotation.edit"(scene, op) {
    const ann = scene.annotations.get(op.annotation);
    if (!ann) throw new OpRejected("not_found", `annotation=${op.annotation}`);
    if (op.anchor !== undefined) checkPatch(scene, op.anchor[0], op.anchor[1]);
    /** @type {Anchor[]} */
    const anchors = op.anchors !== undefined ? op.anchors.map((/** @type {Anchor} */ a) => [...a]) : ann.anchors;
    if (op.anchors !== undefined) {
      if (anchors.length !== ANNOTATION_KINDS[ann.kind]) {
        throw new OpRejected("out_of_range", `anchors has ${anchors.length} items; a ${ann.kind} has ${ANNOTATION_KINDS[ann.kind]}`);
      }
      for (const a of anchors) checkPatch(scene, a[0], a[1]);
    }
    scene.annotations.set(op.annotation, {
      anchor: op.anchor !== undefined ? /** @type {Anchor} */ ([...op.anchor]) : ann.anchor,
      text: op.text ?? ann.text,
      by: ann.by,
      created: ann.created,
      edited: op.ts,
      kind: ann.kind,
      anchors,
    });
  },
  "annotation.remove"(scene, op) {
    if (!scene.annotations.delete(op.annotation)) {
      throw new OpRejected("not_found", `annotation=${op.annotation}`);
    }
  },
  "incision.add"(scene, op) {
    if (scene.incisions.has(op.incision)) throw new OpRejected("exists", `incision=${op.incision}`);
    checkPoints(scene, op.node, op.points);
    scene.incisions.set(op.incision, {
      node: op.node,
      points: op.points.map((/** @type {[number, number, number]} */ p) => [...p]),
      closed: op.closed,
      by: op.by,
      created: op.ts,
    });
  },
  "incision.edit"(scene, op) {
    const inc = scene.incisions.get(op.incision);
    if (!inc) throw new OpRejected("not_found", `incision=${op.incision}`);
    const points = op.points !== undefined ? op.points.map((/** @type {[number, number, number]} */ p) => [...p]) : inc.points;
    checkPoints(scene, inc.node, points);
    scene.incisions.set(op.incision, { ...inc, points, closed: op.closed ?? inc.closed });
  },
  "incision.remove"(scene, op) {
    if (!scene.incisions.delete(op.incision)) throw new OpRejected("not_found", `incision=${op.incision}`);
  },
  "chat.post"(scene, op) {
    scene.chat = [...scene.chat.slice(-(CHAT_KEEP - 1)), { by: op.by, text: op.text, ts: op.ts }];
    scene.chatTotal += 1;
  },
  "role.grant"(scene, op) {
    const p = participantOf(scene, op.participant);
    scene.participants.set(op.participant, { ...p, role: op.role, kicked: false });
  },
  "role.revoke"(scene, op) {
    const p = participantOf(scene, op.participant);
    scene.participants.set(op.participant, { ...p, role: "viewer" });
  },
  "participant.kick"(scene, op) {
    const p = participantOf(scene, op.participant);
    scene.participants.set(op.participant, { ...p, online: false, kicked: true });
  },
  "participant.join"(scene, op) {
    const person = scene.participants.get(op.participant);
    if (person?.kicked) throw new OpRejected("forbidden", `participant=${op.participant} was kicked`);
    // A returning participant keeps the role the scene gave them (grants outlive tokens).
    scene.participants.set(op.participant, {
      name: op.name,
      role: person ? person.role : op.role,
      online: true,
      kicked: false,
    });
  },
  "participant.leave"(scene, op) {
    const p = participantOf(scene, op.participant);
    scene.participants.set(op.participant, { ...p, online: false });
  },
};

/** @type {Map<string, ScenePart>} */
const PARTS = new Map();

/**
 * Register a part and its op types (session/state.py register_part and the op registry; a
 * module of optypes/ does this once, when imported).
 * @param {ScenePart} part
 */
export function registerPart(part) {
  if (PARTS.has(part.key)) throw new Error(`scene part ${part.key} is already registered`);
  for (const type of Object.keys(part.handlers)) {
    if (HANDLERS[type]) throw new Error(`op type ${type} is already registered`);
  }
  PARTS.set(part.key, part);
  Object.assign(HANDLERS, part.handlers);
}

/**
 * @param {Scene} scene
 * @param {string} id node
 * @param {number[][]} points [patch, u, v] each
 */
function checkPoints(scene, id, points) {
  const count = /** @type {ModelInfo} */ (scene.models.get(nodeOf(scene, id).model)).n_patches;
  points.forEach((p, i) => {
    if (p[0] >= count) throw new OpRejected("out_of_range", `points[${i}] patch=${p[0]}`);
  });
}

/**
 * @param {number[]} indices
 * @param {number} count
 */
function checkIndices(indices, count) {
  const top = Math.max(...indices);
  if (top >= count) {
    throw new OpRejected("out_of_range", `indices[${indices.indexOf(top)}]=${top} is outside 0..${count - 1}`);
  }
}

/**
 * Apply one stamped op (a server record) to the scene in place.
 * @param {Scene} scene
 * @param {any} op
 * @throws {OpRejected} when the op does not fit; the scene is then unchanged
 */
export function applyOp(scene, op) {
  const handler = HANDLERS[op.type];
  if (!handler) throw new OpRejected("unknown_type", `type=${op.type} is not an op type`);
  handler(scene, op);
}

// -- canonical encoding ----------------------------------------------------------------------

/** A number that the canonical encoding writes as float64 even when it is integral. */
export class F64 {
  /** @param {number} x */
  constructor(x) {
    this.x = x;
  }
}

/** @param {number[]} xs */
export const floats = (xs) => xs.map((x) => new F64(x));

/**
 * msgpack of a wire value with Python msgpack's choices: shortest ints, float64 for F64,
 * str8/16/32, and map keys in sorted order (ids are ASCII, so code-unit order is byte order).
 * @param {number[]} out bytes
 * @param {any} x
 */
function pack(out, x) {
  const head = (/** @type {number} */ n, /** @type {number} */ fix, /** @type {number} */ fixMax, /** @type {number} */ code) => {
    if (n < fixMax) out.push(fix | n);
    else if (code === 0xd9 && n < 256) out.push(code, n);
    else if (n < 65536) out.push(code + (code === 0xd9 ? 1 : 0), n >> 8, n & 255);
    else out.push(code + (code === 0xd9 ? 2 : 1), n >>> 24, (n >> 16) & 255, (n >> 8) & 255, n & 255);
  };
  const bytes = (/** @type {number} */ code, /** @type {number} */ size, /** @type {(v: DataView) => void} */ put) => {
    const v = new DataView(new ArrayBuffer(size));
    put(v);
    out.push(code, ...new Uint8Array(v.buffer));
  };
  if (x === null) out.push(0xc0);
  else if (x === true || x === false) out.push(x ? 0xc3 : 0xc2);
  else if (x instanceof F64) bytes(0xcb, 8, (v) => v.setFloat64(0, x.x));
  else if (typeof x === "number") {
    if (!Number.isSafeInteger(x)) throw new RangeError(`canonical int ${x} is not a safe integer`);
    if (x >= 0 && x < 128) out.push(x);
    else if (x < 0 && x >= -32) out.push(x & 255);
    else if (x >= 0) {
      if (x < 256) out.push(0xcc, x);
      else if (x < 65536) bytes(0xcd, 2, (v) => v.setUint16(0, x));
      else if (x < 2 ** 32) bytes(0xce, 4, (v) => v.setUint32(0, x));
      else bytes(0xcf, 8, (v) => v.setBigUint64(0, BigInt(x)));
    } else if (x >= -128) bytes(0xd0, 1, (v) => v.setInt8(0, x));
    else if (x >= -32768) bytes(0xd1, 2, (v) => v.setInt16(0, x));
    else if (x >= -(2 ** 31)) bytes(0xd2, 4, (v) => v.setInt32(0, x));
    else bytes(0xd3, 8, (v) => v.setBigInt64(0, BigInt(x)));
  } else if (typeof x === "string") {
    const b = TEXT.encode(x);
    head(b.length, 0xa0, 32, 0xd9);
    for (const c of b) out.push(c);
  } else if (Array.isArray(x)) {
    head(x.length, 0x90, 16, 0xdc);
    for (const item of x) pack(out, item);
  } else {
    const keys = Object.keys(x).sort();
    head(keys.length, 0x80, 16, 0xde);
    for (const k of keys) {
      pack(out, k);
      pack(out, x[k]);
    }
  }
}

const TEXT = new TextEncoder();

/**
 * Entries of a string-keyed map in sorted key order.
 * @template T
 * @param {Map<string, T>} map
 * @returns {[string, T][]}
 */
export function sortedEntries(map) {
  return [...map].sort((a, b) => (a[0] < b[0] ? -1 : a[0] > b[0] ? 1 : 0));
}

/**
 * A string-keyed map as a plain object of converted values.
 * @template T
 * @param {Map<string, T>} map
 * @param {(value: T) => any} convert
 */
const object = (map, convert) => Object.fromEntries([...map].map(([k, v]) => [k, convert(v)]));

/**
 * Sparse lattice edits sorted by index: [index, float...].
 * @param {Map<number, number | number[]>} map
 */
const pairs = (map) =>
  [...map].sort((a, b) => a[0] - b[0]).map(([k, v]) => [k, ...floats(typeof v === "number" ? [v] : v)]);

/** @param {Segment} s */
const segment = (s) => [s[0], new F64(s[1]), new F64(s[2]), new F64(s[3])];

/** @param {Anchor} a */
const anchorWire = (a) => [a[0], a[1], new F64(a[2]), new F64(a[3])];

/**
 * Canonical bytes of the scene (session/scene.py encode_scene, docs/protocol.md section 7):
 * msgpack, keys sorted, every float as float64, so equal scenes give equal bytes everywhere.
 * @param {Scene} scene
 * @returns {Uint8Array}
 */
export function encodeScene(scene) {
  const pb = scene.playback;
  const wire = {
    annotations: object(scene.annotations, (a) => ({
      anchor: anchorWire(a.anchor),
      by: a.by,
      created: new F64(a.created),
      edited: new F64(a.edited),
      text: a.text,
      // Notes keep the keys they had before measurements existed.
      ...(a.kind === "note" ? {} : { anchors: a.anchors.map(anchorWire), kind: a.kind }),
    })),
    chat: scene.chat.map((m) => ({ by: m.by, text: m.text, ts: new F64(m.ts) })),
    chat_total: scene.chatTotal,
    incisions: object(scene.incisions, (i) => ({
      by: i.by,
      closed: i.closed,
      created: new F64(i.created),
      node: i.node,
      points: i.points.map((p) => [p[0], new F64(p[1]), new F64(p[2])]),
    })),
    models: object(scene.models, (m) => ({ ...m })),
    nodes: object(scene.nodes, (n) => ({
      color: floats(n.color),
      edge_weights: pairs(n.edgeWeights),
      model: n.model,
      name: n.name,
      opacity: new F64(n.opacity),
      parent: n.parent,
      transform: floats(n.transform),
      vertex_weights: pairs(n.vertexWeights),
      vertices: pairs(n.vertices),
      visible: n.visible,
      ...(n.locked ? { locked: true } : {}), // absent when unlocked
    })),
    participants: object(scene.participants, (p) => ({ ...p })),
    playback: {
      current: segment(pb.current),
      loop: pb.loop,
      previous: pb.previous === null ? null : segment(pb.previous),
    },
    tracks: object(scene.tracks, (t) => ({ node: t.node, poses: t.poses.map(floats), times: floats(t.times) })),
    v: SCENE_VERSION,
  };
  for (const [key, value] of scene.parts) {
    /** @type {any} */ (wire)[key] = /** @type {ScenePart} */ (PARTS.get(key)).toWire(value);
  }
  /** @type {number[]} */
  const out = [];
  pack(out, wire);
  return Uint8Array.from(out);
}

/**
 * sha256 hex of the canonical encoding.
 * @param {Scene} scene
 */
export function sceneHash(scene) {
  return sha256Hex(encodeScene(scene));
}

const CORE_KEYS = new Set(["annotations", "chat", "chat_total", "incisions", "models", "nodes",
  "participants", "playback", "tracks", "v"]);

/**
 * A scene from its decoded canonical wire form (a snapshot's `scene`).
 * @param {any} wire
 * @returns {Scene}
 * @throws {Error} naming the part at fault when the structure is not the canonical one
 */
export function sceneFromWire(wire) {
  if (!wire || wire.v !== SCENE_VERSION) throw new Error(`scene version is not ${SCENE_VERSION}`);
  const scene = emptyScene();
  let part = "scene";
  try {
    part = "models";
    for (const [k, m] of Object.entries(wire.models)) {
      scene.models.set(k, { n_vertices: m.n_vertices, n_edges: m.n_edges, n_patches: m.n_patches });
    }
    part = "nodes";
    for (const [k, n] of Object.entries(wire.nodes)) {
      scene.nodes.set(k, {
        model: n.model,
        name: n.name,
        transform: [...n.transform],
        opacity: n.opacity,
        visible: n.visible,
        color: [...n.color],
        parent: n.parent,
        vertices: new Map(n.vertices.map((/** @type {number[]} */ r) => [r[0], r.slice(1, 4)])),
        vertexWeights: new Map(n.vertex_weights.map((/** @type {number[]} */ r) => [r[0], r[1]])),
        edgeWeights: new Map(n.edge_weights.map((/** @type {number[]} */ r) => [r[0], r[1]])),
        locked: n.locked === true,
      });
    }
    part = "tracks";
    for (const [k, t] of Object.entries(wire.tracks)) {
      scene.tracks.set(k, { node: t.node, times: [...t.times], poses: t.poses.map((/** @type {number[]} */ p) => [...p]) });
    }
    part = "playback";
    const pb = wire.playback;
    scene.playback = {
      current: /** @type {Segment} */ ([...pb.current]),
      previous: pb.previous === null ? null : /** @type {Segment} */ ([...pb.previous]),
      loop: pb.loop,
    };
    part = "annotations";
    for (const [k, a] of Object.entries(wire.annotations)) {
      scene.annotations.set(k, {
        anchor: /** @type {Anchor} */ ([...a.anchor]),
        text: a.text,
        by: a.by,
        created: a.created,
        edited: a.edited,
        kind: a.kind ?? "note",
        anchors: (a.anchors ?? []).map((/** @type {Anchor} */ b) => [...b]),
      });
    }
    part = "incisions";
    for (const [k, i] of Object.entries(wire.incisions)) {
      scene.incisions.set(k, { node: i.node, points: i.points.map((/** @type {any} */ p) => [...p]), closed: i.closed, by: i.by, created: i.created });
    }
    part = "chat";
    scene.chat = wire.chat.map((/** @type {any} */ m) => ({ by: m.by, text: m.text, ts: m.ts }));
    scene.chatTotal = wire.chat_total;
    part = "participants";
    for (const [k, p] of Object.entries(wire.participants)) {
      scene.participants.set(k, { name: p.name, role: p.role, online: p.online, kicked: p.kicked });
    }
    for (const key of Object.keys(wire)) {
      if (CORE_KEYS.has(key)) continue;
      part = `part ${key}`;
      const registered = PARTS.get(key);
      if (!registered) throw new Error("this client has no such scene part");
      scene.parts.set(key, registered.fromWire(wire[key]));
    }
  } catch (err) {
    throw new Error(`scene ${part} is malformed: ${err}`);
  }
  return scene;
}

// -- evaluation helpers ----------------------------------------------------------------------

/** @param {Scene} scene */
export function trackDuration(scene) {
  let end = 0.0;
  for (const t of scene.tracks.values()) end = Math.max(end, t.times[t.times.length - 1]);
  return end;
}

/**
 * Timeline position (s) at a server time: wrapped when looping, else clamped to the end.
 * @param {Scene} scene
 * @param {number} serverTime
 */
export function playbackPosition(scene, serverTime) {
  const raw = rawPosition(scene.playback, serverTime);
  const duration = trackDuration(scene);
  if (duration <= 0.0) return Math.max(0.0, raw);
  if (scene.playback.loop) return Math.max(0.0, raw) % duration;
  return Math.min(Math.max(0.0, raw), duration);
}

/**
 * Row-major 4x4 pose of a track at time t: translation lerp, quaternion slerp, held before the
 * first and after the last keyframe.
 * @param {Track} track
 * @param {number} t
 * @returns {number[]}
 */
export function trackPose(track, t) {
  const { times, poses } = track;
  let pose;
  if (t <= times[0] || times.length === 1) pose = poses[0];
  else if (t >= times[times.length - 1]) pose = poses[poses.length - 1];
  else {
    // The last keyframe at or before t (bisect_right - 1, as session/timeline.py).
    let i = 0;
    let hi = times.length - 1;
    while (hi - i > 1) {
      const mid = (i + hi) >> 1;
      if (times[mid] <= t) i = mid;
      else hi = mid;
    }
    const s = (t - times[i]) / (times[i + 1] - times[i]);
    const a = poses[i];
    const b = poses[i + 1];
    const qa = a.slice(3);
    let qb = b.slice(3);
    let dot = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3];
    if (dot < 0) {
      qb = qb.map((x) => -x);
      dot = -dot;
    }
    let q;
    if (dot > 0.9995) q = qa.map((x, k) => x + s * (qb[k] - x));
    else {
      const theta = Math.acos(Math.min(1, dot));
      const sa = Math.sin((1 - s) * theta);
      const sb = Math.sin(s * theta);
      q = qa.map((x, k) => (sa * x + sb * qb[k]) / Math.sin(theta));
    }
    pose = [...a.slice(0, 3).map((x, k) => x + s * (b[k] - x)), ...q];
  }
  const norm = Math.hypot(pose[3], pose[4], pose[5], pose[6]);
  const [w, x, y, z] = pose.slice(3).map((c) => c / norm);
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), pose[0],
    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), pose[1],
    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), pose[2],
    0, 0, 0, 1,
  ]; // prettier-ignore
}

/**
 * Row-major product of two 4x4 matrices.
 * @param {number[]} a
 * @param {number[]} b
 */
export function matmul(a, b) {
  const out = new Array(16).fill(0);
  for (let i = 0; i < 4; i++) {
    for (let j = 0; j < 4; j++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[4 * i + k] * b[4 * k + j];
      out[4 * i + j] = s;
    }
  }
  return out;
}

/**
 * World matrix (row-major 4x4) of a node: parent chain, own transform and, with a server time,
 * the poses of its tracks at the playback position, composed in track-id order.
 * @param {Scene} scene
 * @param {string} id
 * @param {number | null} [serverTime]
 * @param {Map<string, number[]>} [override] transforms to use instead of the scene's (drags)
 * @returns {number[]}
 */
export function nodeMatrix(scene, id, serverTime = null, override) {
  const node = nodeOf(scene, id);
  let m = override?.get(id) ?? node.transform;
  if (serverTime !== null) {
    const t = playbackPosition(scene, serverTime);
    for (const [, track] of sortedEntries(scene.tracks)) {
      if (track.node === id) m = matmul(m, trackPose(track, t));
    }
  }
  if (node.parent !== null) m = matmul(nodeMatrix(scene, node.parent, serverTime, override), m);
  return m;
}
