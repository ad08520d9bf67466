// Motion trails in the view: each trail's path over the whole timeline as a polyline (a thin
// tube) in world space (optypes/motion.js trailPath, the points session/trails.py computes), and a bead where
// the point is now. Trails are drawn over the models (no depth test): a condyle's path runs
// inside the skull base, an incisor's behind the lips, and a surgeon reads them through the bone.
//
// A path is recomputed only when what it depends on changed (its trail, the transforms of its
// node's chain, the tracks that move them, the timeline's length); each replaced geometry is
// disposed. The bead follows every frame (nodeMatrix at the frame's time, drags included).

import * as THREE from "three";

import { trailPath, trailsOf, transformPoint } from "./optypes/motion.js";
import { nodeMatrix, trackDuration } from "./scene.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {import("./optypes/motion.js").Trail} Trail
 * @typedef {object} TrailView
 * @property {THREE.Mesh} line  a thin tube along the path
 * @property {THREE.Mesh} bead
 * @property {string} key  what the path was computed from
 * @property {{times: number[], points: Float64Array}} path
 */

/** Bead radius and tube radius, relative to the diagonal of the trail's node model (WebGL
 * draws lines one pixel wide whatever their width: a tube reads as a line at every zoom). */
const BEAD = 0.008;
const TUBE = 0.0022;
/** Sides of the tube. */
const SIDES = 6;
const AXIS_X = new THREE.Vector3(1, 0, 0);
const AXIS_Y = new THREE.Vector3(0, 1, 0);
/** Drawn after the models, over them. */
const ON_TOP = 10;

export class Trails {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, TrailView>} */
    this.views = new Map();
    this.group = new THREE.Group();
    app.viewer.scene.add(this.group);
    this.beadGeometry = new THREE.SphereGeometry(1, 16, 12);
    /** Paths computed so far (for tests: a path is not recomputed when nothing it uses moved). */
    this.computed = 0;
  }

  /** Bring the lines in line with the shown scene (called after every scene change). */
  update() {
    const scene = this.app.shown;
    const trails = scene ? trailsOf(scene) : new Map();
    for (const id of [...this.views.keys()]) if (!trails.has(id)) this.remove(id);
    if (!scene) return;
    const duration = trackDuration(scene);
    for (const [id, trail] of trails) {
      const key = pathKey(scene, trail, duration);
      let view = this.views.get(id);
      if (view?.key === key) continue;
      const path = trailPath(scene, id);
      this.computed += 1;
      const color = new THREE.Color(trail.color[0], trail.color[1], trail.color[2]);
      const geometry = tube(path.points, TUBE * this.diagonal(trail.node));
      if (!view) {
        const line = new THREE.Mesh(geometry, overlay(new THREE.MeshBasicMaterial({ color })));
        const bead = new THREE.Mesh(this.beadGeometry, overlay(new THREE.MeshBasicMaterial({ color })));
        line.renderOrder = bead.renderOrder = ON_TOP;
        line.userData.trail = bead.userData.trail = id;
        this.group.add(line, bead);
        view = { line, bead, key, path };
        this.views.set(id, view);
      } else {
        view.line.geometry.dispose();
        view.line.geometry = geometry;
        /** @type {THREE.MeshBasicMaterial} */ (view.line.material).color.copy(color);
        /** @type {THREE.MeshBasicMaterial} */ (view.bead.material).color.copy(color);
        view.key = key;
        view.path = path;
      }
    }
    this.app.viewer.render();
  }

  /**
   * Put each bead where its point is at the frame's time.
   * @param {Scene} scene  the shown scene
   * @param {number} time  server time of the frame (s)
   * @param {Map<string, number[]>} override  transforms shown instead of the scene's (drags)
   */
  frame(scene, time, override) {
    const trails = trailsOf(scene);
    for (const [id, view] of this.views) {
      const trail = trails.get(id);
      if (!trail || !scene.nodes.has(trail.node)) continue;
      const at = transformPoint(nodeMatrix(scene, trail.node, time, override), trail.point);
      view.bead.position.set(at[0], at[1], at[2]);
      view.bead.scale.setScalar(BEAD * this.diagonal(trail.node));
    }
  }

  /**
   * The diagonal of a node's model (mm), once its surface is shown (100 before).
   * @param {string} node
   */
  diagonal(node) {
    return this.app.viewer.nodes.get(node)?.diagonal ?? 100;
  }

  /** @param {string} id */
  remove(id) {
    const view = this.views.get(id);
    if (!view) return;
    this.views.delete(id);
    this.group.remove(view.line, view.bead);
    view.line.geometry.dispose();
    /** @type {THREE.Material} */ (view.line.material).dispose();
    /** @type {THREE.Material} */ (view.bead.material).dispose();
  }

  /**
   * A trail at a picked surface point: its place in the node's model frame (the exact surface,
   * not the triangles), named and coloured by the Trails section.
   * @param {{node: string, patch: number, u: number, v: number}} hit
   * @param {string} name
   * @param {number[]} color
   */
  pick(hit, name, color) {
    const view = this.app.viewer.nodes.get(hit.node);
    if (!view) return Promise.resolve(null);
    const point = Array.from(view.surface.evaluate([hit.patch], [hit.u], [hit.v]).points);
    return this.app.api.addTrail(hit.node, point, name, color);
  }
}

/**
 * A tube of `radius` around a polyline (xyz interleaved): a ring of SIDES vertices per point,
 * oriented by a frame carried along the line (parallel transport), so it does not twist.
 * @param {Float64Array} points
 * @param {number} radius
 */
function tube(points, radius) {
  const count = points.length / 3;
  const positions = new Float32Array(3 * SIDES * count);
  const at = (/** @type {number} */ k) => new THREE.Vector3(points[3 * k], points[3 * k + 1], points[3 * k + 2]);
  const tangent = new THREE.Vector3();
  const normal = new THREE.Vector3();
  const binormal = new THREE.Vector3();
  const previous = new THREE.Vector3(1, 0, 0);
  for (let k = 0; k < count; k++) {
    tangent.subVectors(at(Math.min(k + 1, count - 1)), at(Math.max(k - 1, 0)));
    if (tangent.lengthSq() === 0) tangent.set(0, 0, 1); // a point that does not move
    tangent.normalize();
    // The normal nearest the last one, perpendicular to this tangent.
    normal.copy(previous).addScaledVector(tangent, -previous.dot(tangent));
    if (normal.lengthSq() < 1e-12) normal.crossVectors(tangent, Math.abs(tangent.x) < 0.9 ? AXIS_X : AXIS_Y);
    normal.normalize();
    previous.copy(normal);
    binormal.crossVectors(tangent, normal);
    const centre = at(k);
    for (let j = 0; j < SIDES; j++) {
      const a = (2 * Math.PI * j) / SIDES;
      const c = Math.cos(a) * radius;
      const s = Math.sin(a) * radius;
      const o = 3 * (SIDES * k + j);
      positions[o] = centre.x + c * normal.x + s * binormal.x;
      positions[o + 1] = centre.y + c * normal.y + s * binormal.y;
      positions[o + 2] = centre.z + c * normal.z + s * binormal.z;
    }
  }
  const index = [];
  for (let k = 0; k + 1 < count; k++) {
    for (let j = 0; j < SIDES; j++) {
      const a = SIDES * k + j;
      const b = SIDES * k + ((j + 1) % SIDES);
      index.push(a, b, a + SIDES, b, b + SIDES, a + SIDES);
    }
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  geometry.setIndex(index);
  geometry.computeBoundingSphere();
  return geometry;
}

/**
 * A material drawn over the models.
 * @template {THREE.Material} M
 * @param {M} material
 * @returns {M}
 */
function overlay(material) {
  material.depthTest = false;
  material.depthWrite = false;
  material.transparent = true; // drawn after the opaque models
  return material;
}

/** @type {WeakMap<object, number>} a serial number per track object (applyOp replaces a track
 * it changes, so a new object is new content) */
const serials = new WeakMap();
let nextSerial = 0;

/** @param {object} thing */
function identity(thing) {
  let serial = serials.get(thing);
  if (serial === undefined) {
    serial = nextSerial++;
    serials.set(thing, serial);
  }
  return serial;
}

/**
 * What a trail's path depends on, as a comparable string.
 * @param {Scene} scene
 * @param {Trail} trail
 * @param {number} duration
 */
function pathKey(scene, trail, duration) {
  const parts = [trail.point.join(","), duration];
  for (let id = /** @type {string | null} */ (trail.node); id !== null; ) {
    const node = scene.nodes.get(id);
    if (!node) break;
    parts.push(id, node.transform.join(","));
    for (const [k, t] of scene.tracks) if (t.node === id) parts.push(k, identity(t));
    id = node.parent;
  }
  return parts.join("|");
}
