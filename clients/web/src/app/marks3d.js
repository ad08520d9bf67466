// How marks are drawn: every size is in screen pixels, whatever the zoom and the model's units.
// Points on a surface (pins, pointers, the points of a measurement or of the line being drawn)
// are discs of a fixed pixel size; incision lines and measurement segments are three.js wide
// lines (Line2) of a fixed pixel width. Both are depth-tested with a small pull towards the
// camera, so they sit on the surface instead of half inside it, and a mark behind the model is
// hidden by it. Text (pin notes, measurement values, pointer names) goes in HTML labels over the
// canvas, placed every frame at the projected point: crisp at any zoom, readable on any
// surface, and clickable (a click on a pin's label selects it).
//
// What is in the view's frame of a node (pins, incisions) lives in that node's overlay group
// and moves with it; what spans nodes (a distance from the skull to the mandible) is placed in
// world space every frame.

import * as THREE from "three";
import { Line2 } from "three/addons/lines/Line2.js";
import { LineGeometry } from "three/addons/lines/LineGeometry.js";
import { LineMaterial } from "three/addons/lines/LineMaterial.js";

import { cssColor } from "./colors.js";

/**
 * @typedef {import("./viewer.js").Viewer} Viewer
 * @typedef {import("./viewer.js").NodeView} NodeView
 * @typedef {import("./viewer.js").SurfacePoint} SurfacePoint
 * @typedef {object} Disc  a point mark on a node's surface
 * @property {SurfacePoint} at
 * @property {number} color
 * @property {number} size  diameter, CSS pixels
 * @property {string} [label]  text shown beside it
 * @property {string} [id]  mark id (pins: clicking the label selects it)
 * @property {boolean} [selected]
 * @typedef {object} Stroke  a polyline on a node's surface
 * @property {SurfacePoint[]} points
 * @property {boolean} closed
 * @property {number} color
 * @property {number} width  CSS pixels
 * @property {string} [id]
 * @typedef {object} Span  a measurement: segments between surface points of any nodes
 * @property {string} id
 * @property {{node: string, at: SurfacePoint}[]} points
 * @property {() => string} text  its label now (the value moves with the models)
 * @property {number} color
 * @property {boolean} [selected]
 */

/** Pixel sizes of the marks (docs/web-client.md). */
export const SIZES = { pin: 14, selected: 20, pointer: 12, draft: 9, measure: 10, line: 3, lineSelected: 5 };

/** The pull towards the camera in clip space (z / w), about 1 % of the camera distance with
 * the view's near plane at 1 % of it: enough to lift a mark out of the triangles around it,
 * too little to show one through the model. */
const DEPTH_PULL = 2e-4;

/**
 * Pull a material's vertices towards the camera by DEPTH_PULL after projection.
 * @param {THREE.Material} material
 */
function pullTowardsCamera(material) {
  material.onBeforeCompile = (shader) => {
    const pull = `gl_Position.z -= ${DEPTH_PULL.toExponential()} * gl_Position.w;`;
    if (shader.vertexShader.includes("#include <project_vertex>")) {
      shader.vertexShader = shader.vertexShader.replace("#include <project_vertex>", `#include <project_vertex>\n${pull}`);
    } else {
      shader.vertexShader = shader.vertexShader.replace("gl_Position = clip;", `gl_Position = clip;\n${pull}`);
    }
  };
}

const _world = new THREE.Vector3();
const _normal = new THREE.Vector3();
const _eye = new THREE.Vector3();

export class MarkLayer {
  /**
   * @param {Viewer} viewer
   * @param {HTMLElement} labels  the element over the canvas that holds the labels
   * @param {(id: string) => void} onLabelClick
   */
  constructor(viewer, labels, onLabelClick) {
    this.viewer = viewer;
    this.labels = labels;
    this.onLabelClick = onLabelClick;
    /** One 1-point geometry at the origin for every disc: a disc is placed by its position. */
    this.dot = new THREE.BufferGeometry().setAttribute("position", new THREE.Float32BufferAttribute([0, 0, 0], 3));
    this.disc = discTexture();
    /** @type {Map<string, THREE.Material>} kept for the page's lifetime (see material()) */
    this.materials = new Map();
    /** World-space group of the measurement segments. */
    this.spans = new THREE.Group();
    viewer.scene.add(this.spans);
    /** @type {Span[]} */
    this.spanList = [];
    /** @type {{object: THREE.Object3D, node: NodeView, normal: THREE.Vector3, label: HTMLElement}[]} */
    this.placed = [];
    /** @type {Map<string, HTMLElement>} labels by key, reused from one update to the next */
    this.elements = new Map();
  }

  /**
   * One material per kind, colour and size (a handful): one made again on every update would
   * compile its shader program again.
   * @param {"disc" | "line"} kind
   * @param {number} color
   * @param {number} size
   */
  material(kind, color, size) {
    const key = `${kind}:${color}:${size}`;
    let material = this.materials.get(key);
    if (!material) {
      material = kind === "disc"
        ? new THREE.PointsMaterial({ color, size, sizeAttenuation: false, map: this.disc, alphaTest: 0.5, transparent: false })
        : new LineMaterial({ color, linewidth: size, worldUnits: false });
      pullTowardsCamera(material);
      this.materials.set(key, material);
    }
    return material;
  }

  /**
   * Replace the marks of one node: discs and polylines on its current tessellation.
   * @param {NodeView} view
   * @param {Disc[]} discs
   * @param {Stroke[]} strokes
   * @param {(label: string, key: string, disc: Disc) => HTMLElement} label  makes a disc's label
   */
  setNodeMarks(view, discs, strokes, label) {
    this.viewer.clearOverlays(view);
    for (const disc of discs) {
      const points = new THREE.Points(this.dot, this.material("disc", disc.color, disc.size));
      points.userData.sharedGeometry = true;
      points.renderOrder = 2;
      const normal = new THREE.Vector3();
      this.viewer.surfacePoint(view, disc.at, points.position, 0, normal);
      view.overlays.add(points);
      if (disc.label !== undefined) {
        const key = `${view.id}|${disc.id ?? disc.label}`;
        this.placed.push({ object: points, node: view, normal, label: label(disc.label, key, disc) });
      }
    }
    for (const stroke of strokes) {
      const at = stroke.points.map((p) => this.viewer.surfacePoint(view, p, new THREE.Vector3(), 0));
      if (stroke.closed && at.length > 2) at.push(at[0]);
      const geometry = new LineGeometry().setPositions(at.flatMap((p) => [p.x, p.y, p.z]));
      const line = new Line2(geometry, /** @type {LineMaterial} */ (this.material("line", stroke.color, stroke.width)));
      line.renderOrder = 1;
      view.overlays.add(line);
    }
  }

  /**
   * A label element for `key` (made once, then reused), with its text and colour.
   * @param {string} key
   * @param {string} text
   * @param {number} color
   * @param {string} kind  css class: pin, pointer, measure
   * @param {string} [id]  mark id, for the click that selects it
   */
  label(key, text, color, kind, id) {
    let el = this.elements.get(key);
    if (!el) {
      el = document.createElement("div");
      el.className = `label ${kind}`;
      if (id) {
        el.dataset.mark = id;
        el.addEventListener("pointerdown", (e) => e.stopPropagation());
        el.addEventListener("click", () => this.onLabelClick(id));
      }
      this.labels.append(el);
      this.elements.set(key, el);
    }
    if (el.textContent !== text) el.textContent = text;
    el.style.borderColor = cssColor(color);
    el.dataset.live = "1";
    return el;
  }

  /** Start an update: every label not used again by its end is removed. */
  begin() {
    this.placed = [];
    for (const el of this.elements.values()) el.dataset.live = "";
  }

  /**
   * End an update: drop unused labels, place the measurement segments.
   * @param {Span[]} spans
   */
  end(spans) {
    for (const [key, el] of this.elements) {
      if (!el.dataset.live) {
        el.remove();
        this.elements.delete(key);
      }
    }
    for (const child of [...this.spans.children]) {
      /** @type {any} */ (child).geometry?.dispose();
      this.spans.remove(child);
    }
    this.spanList = spans;
    for (const span of spans) {
      const line = new Line2(new LineGeometry(), /** @type {LineMaterial} */ (this.material("line", span.color, span.selected ? SIZES.lineSelected : SIZES.line)));
      line.userData.span = span;
      line.renderOrder = 1;
      this.spans.add(line);
    }
    this.frame();
  }

  /**
   * Every frame: measurement segments at their anchors' world positions, labels at their
   * points' projections (dimmed where the surface there faces away from the camera).
   */
  frame() {
    const viewer = this.viewer;
    viewer.scene.updateMatrixWorld();
    viewer.camera.updateMatrixWorld();
    const rect = { w: viewer.canvas.clientWidth, h: viewer.canvas.clientHeight };
    for (const line of this.spans.children) {
      const span = /** @type {Span} */ (line.userData.span);
      const world = span.points.map(({ node, at }) => this.worldPoint(node, at));
      line.visible = !world.some((p) => p === null);
      if (!line.visible) continue;
      const positions = /** @type {THREE.Vector3[]} */ (world).flatMap((p) => [p.x, p.y, p.z]);
      // A new geometry only when the points moved (a track plays, a model is dragged).
      const key = positions.map((x) => x.toFixed(4)).join(",");
      if (line.userData.key === key) continue;
      line.userData.key = key;
      const old = /** @type {Line2} */ (line).geometry;
      /** @type {Line2} */ (line).geometry = new LineGeometry().setPositions(positions);
      old.dispose();
    }
    _eye.copy(viewer.camera.position);
    for (const { object, node, normal, label } of this.placed) {
      object.getWorldPosition(_world);
      _normal.copy(normal).transformDirection(node.group.matrixWorld);
      const facing = _normal.dot(_eye.clone().sub(_world)) >= 0;
      this.place(label, _world, rect, facing, object.visible && node.group.visible);
    }
    for (const line of this.spans.children) {
      const span = /** @type {Span} */ (line.userData.span);
      const el = this.elements.get(`span|${span.id}`);
      if (!el) continue;
      const text = span.text();
      if (el.textContent !== text) el.textContent = text;
      const world = span.points.map(({ node, at }) => this.worldPoint(node, at));
      if (world.some((p) => p === null)) {
        el.hidden = true;
        continue;
      }
      const points = /** @type {THREE.Vector3[]} */ (world);
      // Distance: the middle of the segment; angle: its vertex.
      const at = points.length === 2 ? points[0].clone().lerp(points[1], 0.5) : points[1];
      this.place(el, at, rect, true, true);
    }
  }

  /**
   * @param {HTMLElement} el
   * @param {THREE.Vector3} world
   * @param {{w: number, h: number}} rect
   * @param {boolean} facing
   * @param {boolean} shown
   */
  place(el, world, rect, facing, shown) {
    const p = world.clone().project(this.viewer.camera);
    const visible = shown && p.z > -1 && p.z < 1 && Math.abs(p.x) <= 1.05 && Math.abs(p.y) <= 1.05;
    el.hidden = !visible;
    if (!visible) return;
    const x = ((p.x + 1) / 2) * rect.w;
    const y = ((1 - p.y) / 2) * rect.h;
    el.style.transform = `translate(${x.toFixed(1)}px, ${y.toFixed(1)}px)`;
    el.classList.toggle("behind", !facing);
  }

  /**
   * World position of a surface point of a node on its current tessellation (null if the node
   * is not shown).
   * @param {string} node
   * @param {SurfacePoint} at
   */
  worldPoint(node, at) {
    const view = this.viewer.nodes.get(node);
    if (!view || !view.group.visible) return null;
    return this.viewer.surfacePoint(view, at, new THREE.Vector3(), 0).applyMatrix4(view.group.matrixWorld);
  }
}

/** A white disc with a dark rim, tinted by the material colour. */
function discTexture() {
  const size = 64;
  const canvas = document.createElement("canvas");
  canvas.width = canvas.height = size;
  const g = /** @type {CanvasRenderingContext2D} */ (canvas.getContext("2d"));
  g.beginPath();
  g.arc(size / 2, size / 2, size / 2 - 2, 0, 2 * Math.PI);
  g.fillStyle = "#202020";
  g.fill();
  g.beginPath();
  g.arc(size / 2, size / 2, size / 2 - 9, 0, 2 * Math.PI);
  g.fillStyle = "#ffffff";
  g.fill();
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  return texture;
}
