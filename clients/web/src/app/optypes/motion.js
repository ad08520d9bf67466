// Recorded motion: `track.extend` (a track longer than one op) and the `trails` scene part
// with `trail.add` / `trail.remove`, a port of session/optypes/motion.py; and where a trail's
// point is over the timeline, a port of session/trails.py (trailTimes, trailPath). DOM-free;
// tested in Node against records, hashes and paths the Python server computed
// (tests/golden/v1/parts/motion.json).

import { OpRejected, floats, matmul, registerPart, sortedEntries, trackDuration, trackPose } from "../scene.js";

/**
 * @typedef {import("../scene.js").Scene} Scene
 * @typedef {object} Trail  a point of a node's model whose path over the timeline is drawn
 * @property {string} node
 * @property {number[]} point  model frame (mm)
 * @property {string} name
 * @property {number[]} color  rgb in [0, 1]
 * @property {string} by
 */

const MAX_TRAILS = 64;
/** Keyframes of all the scene's tracks together (64 tracks of 2,000). */
const MAX_SCENE_KEYFRAMES = 64 * 2000;
/** Intervals of the uniform grid every trail's times include (session/trails.py TRAIL_GRID). */
export const TRAIL_GRID = 256;
/** Sample times of one trail at most (session/trails.py MAX_TRAIL_SAMPLES). */
export const MAX_TRAIL_SAMPLES = 2048;

/**
 * The scene's trails (an empty map when it has none).
 * @param {Scene} scene
 * @returns {Map<string, Trail>}
 */
export function trailsOf(scene) {
  return scene.parts.get("trails") ?? new Map();
}

/**
 * @param {Scene} scene
 * @param {Map<string, Trail>} table  empty removes the part
 */
function setTrails(scene, table) {
  if (table.size) scene.parts.set("trails", table);
  else scene.parts.delete("trails");
}

/** @type {Record<string, (scene: Scene, op: any) => void>} */
const HANDLERS = {
  "track.extend"(scene, op) {
    const track = scene.tracks.get(op.track);
    if (!track) throw new OpRejected("not_found", `track=${JSON.stringify(op.track)} is not a track of the scene`);
    const last = track.times[track.times.length - 1];
    if (op.times[0] <= last) {
      throw new OpRejected("bad_value", `times[0]=${op.times[0]} is not after the track's last time ${last}`);
    }
    let held = 0;
    for (const t of scene.tracks.values()) held += t.times.length;
    if (held + op.times.length > MAX_SCENE_KEYFRAMES) {
      throw new OpRejected("limit", `the scene's tracks hold ${held} keyframes`);
    }
    scene.tracks.set(op.track, {
      node: track.node,
      times: [...track.times, ...op.times],
      poses: [...track.poses, ...op.poses.map((/** @type {number[]} */ p) => [...p])],
    });
  },
  "trail.add"(scene, op) {
    const table = trailsOf(scene);
    if (table.has(op.trail)) throw new OpRejected("exists", `trail=${op.trail} already exists`);
    if (table.size >= MAX_TRAILS) throw new OpRejected("limit", `the scene already has ${MAX_TRAILS} trails`);
    if (!scene.nodes.has(op.node)) throw new OpRejected("not_found", `node=${JSON.stringify(op.node)} is not a node of the scene`);
    const next = new Map(table);
    next.set(op.trail, { node: op.node, point: [...op.point], name: op.name, color: [...op.color], by: op.by });
    setTrails(scene, next);
  },
  "trail.remove"(scene, op) {
    const table = trailsOf(scene);
    if (!table.has(op.trail)) throw new OpRejected("not_found", `trail=${op.trail} is not a trail of the scene`);
    const next = new Map(table);
    next.delete(op.trail);
    setTrails(scene, next);
  },
};

/**
 * The part's canonical structure (session/optypes/motion.py _to_wire).
 * @param {Map<string, Trail>} table
 */
function toWire(table) {
  /** @type {Record<string, any>} */
  const out = {};
  for (const [k, t] of table) {
    out[k] = { by: t.by, color: floats(t.color), name: t.name, node: t.node, point: floats(t.point) };
  }
  return out;
}

/**
 * @param {any} wire
 * @returns {Map<string, Trail>}
 */
function fromWire(wire) {
  const table = new Map();
  for (const [k, t] of Object.entries(wire)) {
    if (t.point.length !== 3 || t.color.length !== 3) throw new Error(`trail ${k} is not a point and a colour`);
    table.set(k, { node: t.node, point: [...t.point], name: t.name, color: [...t.color], by: t.by });
  }
  return table;
}

/**
 * node.remove takes the node's trails along.
 * @param {Scene} scene
 * @param {string} node
 */
function dropNode(scene, node) {
  const table = trailsOf(scene);
  setTrails(scene, new Map([...table].filter(([, t]) => t.node !== node)));
}

registerPart({ key: "trails", handlers: HANDLERS, toWire, fromWire, dropNode });

// -- where a trail's point is ------------------------------------------------------------------

/**
 * The node and its ancestors, the node first.
 * @param {Scene} scene
 * @param {string} id
 */
function chain(scene, id) {
  /** @type {string[]} */
  const out = [];
  for (let current = /** @type {string | null} */ (id); current !== null; ) {
    out.push(current);
    current = /** @type {import("../scene.js").SceneNode} */ (scene.nodes.get(current)).parent;
  }
  return out;
}

/**
 * Timeline positions (s) at which a trail of node `id` is sampled, increasing: the keyframe
 * times within [0, D] of every track moving the node or an ancestor, merged with the grid
 * D * i / TRAIL_GRID; past MAX_TRAIL_SAMPLES times, the grid D * i / (MAX_TRAIL_SAMPLES - 1)
 * instead; [0] without tracks (session/trails.py trail_times).
 * @param {Scene} scene
 * @param {string} id
 * @returns {number[]}
 */
export function trailTimes(scene, id) {
  const duration = trackDuration(scene);
  if (duration <= 0) return [0];
  const moved = new Set(chain(scene, id));
  /** @type {number[]} */
  const all = [];
  for (let i = 0; i <= TRAIL_GRID; i++) all.push((duration * i) / TRAIL_GRID);
  for (const track of scene.tracks.values()) if (moved.has(track.node)) all.push(...track.times);
  all.sort((a, b) => a - b);
  /** @type {number[]} */
  const times = [];
  for (const t of all) if (t >= 0 && t <= duration && t !== times[times.length - 1]) times.push(t);
  if (times.length <= MAX_TRAIL_SAMPLES) return times;
  /** @type {number[]} */
  const grid = [];
  for (let i = 0; i < MAX_TRAIL_SAMPLES; i++) grid.push((duration * i) / (MAX_TRAIL_SAMPLES - 1));
  return grid;
}

/**
 * Row-major world matrix of a node at a timeline position: parents, transform and its tracks'
 * poses (track-id order), as nodeMatrix gives it while the timeline stands at `position`.
 * @param {Scene} scene
 * @param {string} id
 * @param {number} position  s
 * @returns {number[]}
 */
export function nodeMatrixAt(scene, id, position) {
  const node = /** @type {import("../scene.js").SceneNode} */ (scene.nodes.get(id));
  let m = node.transform;
  for (const [, track] of sortedEntries(scene.tracks)) if (track.node === id) m = matmul(m, trackPose(track, position));
  if (node.parent !== null) m = matmul(nodeMatrixAt(scene, node.parent, position), m);
  return m;
}

/**
 * A row-major affine matrix applied to a point.
 * @param {number[]} m
 * @param {number[]} p
 */
export const transformPoint = (m, p) =>
  [0, 4, 8].map((r) => m[r] * p[0] + m[r + 1] * p[1] + m[r + 2] * p[2] + m[r + 3]);

/**
 * A trail's path: timeline positions (s) and world points (mm, xyz interleaved).
 * @param {Scene} scene
 * @param {string} id
 * @returns {{times: number[], points: Float64Array}}
 */
export function trailPath(scene, id) {
  const trail = trailsOf(scene).get(id);
  if (!trail) throw new OpRejected("not_found", `trail=${id} is not a trail of the scene`);
  const times = trailTimes(scene, trail.node);
  const points = new Float64Array(3 * times.length);
  times.forEach((t, k) => points.set(transformPoint(nodeMatrixAt(scene, trail.node, t), trail.point), 3 * k));
  return { times, points };
}
