// The 3D view: one three.js mesh per scene node, tessellated locally from its Lattice surface,
// with pins, incision lines, others' pointers, an orbit camera and the presenter's gizmo.
//
// Renders on demand (and every frame only while playback runs). Every level-of-detail swap and
// every removal disposes the geometry it replaces, so renderer.info.memory stays flat. The
// gizmo's code is loaded apart (loadGizmo), after the first frame: no first frame needs it.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

/**
 * @typedef {import("../lattice/surface.js").LatticeSurface} LatticeSurface
 * @typedef {{patch: number, u: number, v: number}} SurfacePoint
 * @typedef {object} NodeView
 * @property {string} id
 * @property {THREE.Group} group     world matrix of the node
 * @property {THREE.Mesh} mesh
 * @property {LatticeSurface} surface
 * @property {number} diagonal
 * @property {THREE.Group} overlays  pins, incisions, pointers (children of group)
 */

// Module-scope scratch, reused in hot paths.
const _m = new THREE.Matrix4();
const _v = new THREE.Vector3();
const _ndc = new THREE.Vector2();
const _ray = new THREE.Raycaster();

/**
 * Row-major 16 numbers to a THREE.Matrix4.
 * @param {number[]} rows
 * @param {THREE.Matrix4} [out]
 */
export function matrixFromRows(rows, out = new THREE.Matrix4()) {
  // @ts-ignore: set takes exactly 16 numbers
  return out.set(...rows);
}

/**
 * THREE.Matrix4 to 16 row-major numbers with an exact affine last row.
 * @param {THREE.Matrix4} m
 */
export function rowsFromMatrix(m) {
  const e = m.elements; // column-major
  return [e[0], e[4], e[8], e[12], e[1], e[5], e[9], e[13], e[2], e[6], e[10], e[14], 0, 0, 0, 1];
}

/** A node surface's material (one per node; they share their shader program). */
const nodeMaterial = () => new THREE.MeshStandardMaterial({ roughness: 0.55, side: THREE.DoubleSide });

/**
 * A node's opacity, and the blending it needs.
 * @param {THREE.Material} material
 * @param {number} opacity
 */
export function setOpacity(material, opacity) {
  material.opacity = opacity;
  material.transparent = opacity < 1;
  material.depthWrite = opacity >= 1;
}

/** The largest tessellation number the automatic level of detail picks. */
const MAX_AUTO_N = 16;
/** Triangles the automatic level of detail allows on a GPU, and under software rendering. */
const GPU_TRIANGLES = 2_000_000;
const SOFTWARE_TRIANGLES = 150_000;

export class Viewer {
  /** @param {HTMLCanvasElement} canvas */
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x20242b);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.1, 1e5);
    this.camera.position.set(0, -250, 120);
    this.camera.up.set(0, 0, 1);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 1.6));
    const key = new THREE.DirectionalLight(0xffffff, 1.8);
    key.position.set(0.4, -0.3, 1);
    this.camera.add(key);
    this.scene.add(this.camera);
    this.orbit = new OrbitControls(this.camera, canvas);
    this.orbit.addEventListener("change", () => {
      this.render();
      this.onCamera?.();
    });
    // Once the user turns the camera, models that load later no longer re-frame the view.
    this.orbit.addEventListener("start", () => (this.framed = true));
    /** @type {import("three/addons/controls/TransformControls.js").TransformControls | null} */
    this.gizmo = null;
    /** @type {Promise<void> | null} */
    this.gizmoLoaded = null;
    /** @type {string | null} node the gizmo is on (or goes on once loaded) */
    this.selected = null;
    /** @type {"translate" | "rotate"} */
    this.mode = "translate";
    /** What the gizmo moves: a stand-in for the selected node's world matrix. */
    this.proxy = new THREE.Object3D();
    this.scene.add(this.proxy);
    /** @type {Map<string, NodeView>} */
    this.nodes = new Map();
    /** @type {{node: string, local: THREE.Vector3} | null} a picked pivot (setPivot) */
    this.pivot = null;
    this.n = 4;
    this.pending = false;
    this.animate = false;
    /** @type {(() => void) | undefined} */
    this.onFrame = undefined;
    /** @type {(() => void) | undefined} */
    this.onCamera = undefined;
    /** @type {(() => void) | undefined} */
    this.onDrag = undefined;
    /** @type {(() => void) | undefined} */
    this.onDragEnd = undefined;
    /** @type {(() => void) | undefined} after each frame is drawn */
    this.onRendered = undefined;
    this.framed = false;
    this.frames = 0;
    const gl = this.renderer.getContext();
    const debug = gl.getExtension("WEBGL_debug_renderer_info");
    /** Rasterised on the CPU (SwiftShader, llvmpipe): far fewer triangles per frame. */
    this.softwareRendering = /swiftshader|llvmpipe|software/i.test(
      String(gl.getParameter(debug ? debug.UNMASKED_RENDERER_WEBGL : gl.RENDERER)),
    );
    /** @type {THREE.Material[]} materials of warmUp, kept so that its programs stay cached */
    this.warmed = [];
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.warmUp();
  }

  /**
   * Compile now the shader programs a first frame draws (surfaces opaque and faded), so that the GPU compiles them while the page waits for its models, not when the
   * first frame is drawn (hundreds of ms under software rendering).
   */
  warmUp() {
    const empty = new THREE.BufferGeometry();
    const group = new THREE.Group();
    for (const opacity of [1, 0.5]) {
      const material = nodeMaterial();
      setOpacity(material, opacity);
      this.warmed.push(material);
      group.add(new THREE.Mesh(empty, material));
    }
    this.renderer.compile(group, this.camera, this.scene);
    empty.dispose();
  }

  resize() {
    const w = this.canvas.clientWidth || 1;
    const h = this.canvas.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  /** Ask for a frame (coalesced into the next animation frame). */
  render() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.onFrame?.();
      this.renderer.render(this.scene, this.camera);
      this.frames += 1;
      this.onRendered?.();
      if (this.animate) this.render();
    });
  }

  /**
   * Show a node's surface (replacing any previous one of that id).
   * @param {string} id
   * @param {LatticeSurface} surface
   * @param {import("./prepare.js").FirstTessellation | null} [first] render arrays of the
   *   surface already evaluated (the model worker's), used if they are at the current n
   */
  addNode(id, surface, first = null) {
    const shown = this.nodes.get(id);
    if (shown) {
      // Same group and material, new geometry: disposing the material would release its
      // shader program, and compiling it again is slow (seconds under software GL).
      shown.surface = surface;
      shown.diagonal = surface.scale;
      this.tessellate(shown, first);
      return shown;
    }
    const group = new THREE.Group();
    group.matrixAutoUpdate = false;
    const mesh = new THREE.Mesh(new THREE.BufferGeometry(), nodeMaterial());
    mesh.userData.node = id;
    const overlays = new THREE.Group();
    group.add(mesh, overlays);
    this.scene.add(group);
    const s = surface.scale;
    /** @type {NodeView} */
    const view = { id, group, mesh, surface, diagonal: s, overlays };
    this.nodes.set(id, view);
    this.tessellate(view, first);
    return view;
  }

  /** @param {string} id */
  removeNode(id) {
    const view = this.nodes.get(id);
    if (!view) return;
    if (this.gizmo?.object && this.selected === id) this.select(null);
    view.mesh.geometry.dispose();
    /** @type {THREE.Material} */ (view.mesh.material).dispose();
    this.clearOverlays(view);
    this.scene.remove(view.group);
    this.nodes.delete(id);
    this.render();
  }

  /** @param {NodeView} view */
  clearOverlays(view) {
    // Overlay materials are shared and kept (marks3d.js); geometries are not, unless marked.
    for (const child of [...view.overlays.children]) {
      if (!child.userData.sharedGeometry) /** @type {any} */ (child).geometry?.dispose();
      view.overlays.remove(child);
    }
  }

  /**
   * Tessellate one node at the current n into a fresh geometry; the old one is disposed.
   * @param {NodeView} view
   * @param {import("./prepare.js").FirstTessellation | null} [first] its arrays, if evaluated
   */
  tessellate(view, first = null) {
    const plan = view.surface.plan(this.n);
    const geometry = new THREE.BufferGeometry();
    const ready = first !== null && first.n === this.n && first.positions.length === 3 * plan.nSplit;
    const positions = ready ? first.positions : new Float32Array(3 * plan.nSplit);
    const normals = ready ? first.normals : new Float32Array(3 * plan.nSplit);
    if (!ready) view.surface.evaluateInto(this.n, positions, normals);
    geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    geometry.setAttribute("normal", new THREE.BufferAttribute(normals, 3));
    geometry.setIndex(new THREE.BufferAttribute(plan.splitFaces, 1));
    geometry.computeBoundingSphere();
    view.mesh.geometry.dispose();
    view.mesh.geometry = geometry;
    this.render();
  }

  /**
   * Re-evaluate positions in place after the lattice moved (warm path, same plan).
   * @param {NodeView} view
   */
  refresh(view) {
    const geometry = view.mesh.geometry;
    const pos = /** @type {THREE.BufferAttribute} */ (geometry.getAttribute("position"));
    const nor = /** @type {THREE.BufferAttribute} */ (geometry.getAttribute("normal"));
    view.surface.evaluateInto(this.n, /** @type {Float32Array} */ (pos.array), /** @type {Float32Array} */ (nor.array));
    pos.needsUpdate = true;
    nor.needsUpdate = true;
    geometry.computeBoundingSphere();
    this.render();
  }

  /** @param {number} n */
  setTessellation(n) {
    this.n = n;
    for (const view of this.nodes.values()) this.tessellate(view);
  }

  /**
   * The largest tessellation number (1..MAX_AUTO_N) this machine affords for the shown nodes:
   * one warm re-tessellation of all of them (what a lattice edit costs) within `msBudget` at
   * the speed measured now, and a triangle count its renderer draws smoothly. The speed is
   * the fastest of a few passes at the current n into the current buffers (same values,
   * nothing redrawn): the first ones after a model loads still run partly unoptimised.
   * @param {number} msBudget
   */
  affordableDetail(msBudget) {
    let patches = 0;
    let vertices = 0;
    for (const view of this.nodes.values()) {
      patches += view.surface.nPatches;
      vertices += view.mesh.geometry.getAttribute("position").count;
    }
    let fastest = Infinity;
    for (let pass = 0, spent = 0; pass < 5 && spent < 40; pass++) {
      const start = performance.now();
      for (const view of this.nodes.values()) {
        const geometry = view.mesh.geometry;
        const positions = /** @type {Float32Array} */ (geometry.getAttribute("position").array);
        const normals = /** @type {Float32Array} */ (geometry.getAttribute("normal").array);
        view.surface.evaluateInto(this.n, positions, normals);
      }
      const ms = performance.now() - start;
      fastest = Math.min(fastest, ms);
      spent += ms;
    }
    const msPerVertex = fastest / Math.max(vertices, 1);
    const triangleBudget = this.softwareRendering ? SOFTWARE_TRIANGLES : GPU_TRIANGLES;
    // About n^2 render vertices and exactly 2 n^2 triangles per sub-patch.
    const fits = (/** @type {number} */ n) =>
      msPerVertex * patches * n * n <= msBudget && 2 * patches * n * n <= triangleBudget;
    let n = 1;
    while (n < MAX_AUTO_N && fits(n + 1)) n++;
    return { n, msPerVertex, patches, msBudget, triangleBudget, softwareRendering: this.softwareRendering };
  }

  /** Triangles of every node at the current n (2 n^2 per sub-patch). */
  triangleCount() {
    let count = 0;
    for (const view of this.nodes.values()) count += view.surface.plan(this.n).nTriangles;
    return count;
  }

  /**
   * Point on the current tessellation at sub-patch parameters, in the node's frame: the
   * triangle of the (u, v) grid cell, interpolated, so pins lie on the rendered surface at
   * every n.
   * @param {NodeView} view
   * @param {SurfacePoint} at
   * @param {THREE.Vector3} out
   * @param {number} [lift] offset along the normal, relative to the diagonal
   * @param {THREE.Vector3} [normal] receives the unit normal there (node frame)
   */
  surfacePoint(view, at, out, lift = 2e-3, normal = _v) {
    const n = this.n;
    const plan = view.surface.plan(n);
    const pos = /** @type {Float32Array} */ (view.mesh.geometry.getAttribute("position").array);
    const nor = /** @type {Float32Array} */ (view.mesh.geometry.getAttribute("normal").array);
    const i = Math.min(Math.floor(at.u * n), n - 1);
    const j = Math.min(Math.floor(at.v * n), n - 1);
    const a = at.u * n - i;
    const b = at.v * n - j;
    // Triangles of cell (i, j): (00, 10, 11) where a >= b, else (00, 11, 01) (tessellate.js).
    const t = 3 * (2 * ((at.patch * n + j) * n + i) + (a >= b ? 0 : 1));
    const f = plan.splitFaces;
    const w = a >= b ? [1 - a, a - b, b] : [1 - b, a, b - a];
    out.set(0, 0, 0);
    normal.set(0, 0, 0);
    for (let k = 0; k < 3; k++) {
      const r = 3 * f[t + k];
      out.x += w[k] * pos[r];
      out.y += w[k] * pos[r + 1];
      out.z += w[k] * pos[r + 2];
      normal.x += w[k] * nor[r];
      normal.y += w[k] * nor[r + 1];
      normal.z += w[k] * nor[r + 2];
    }
    // Lift overlays a hair off the surface so they are not hidden in it.
    return out.addScaledVector(normal.normalize(), lift * view.diagonal);
  }

  /**
   * The surface point under a canvas position: ray pick on the triangles, refined by
   * projection onto the exact surface. The ray passes through the nodes `pickable` refuses.
   * @param {number} x client pixels
   * @param {number} y
   * @param {(id: string) => boolean} [pickable] default: every visible node
   * @returns {{node: string, patch: number, u: number, v: number, distance: number, point: number[]} | null}
   *   distance: from the ray hit to the surface, relative to the model's diagonal; point: the
   *   hit in world coordinates
   */
  pick(x, y, pickable = () => true) {
    const rect = this.canvas.getBoundingClientRect();
    _ndc.set(((x - rect.left) / rect.width) * 2 - 1, -((y - rect.top) / rect.height) * 2 + 1);
    const ray = _ray;
    ray.setFromCamera(_ndc, this.camera);
    const meshes = [...this.nodes.values()].filter((view) => view.group.visible && pickable(view.id)).map((view) => view.mesh);
    const hit = ray.intersectObjects(meshes, false)[0];
    if (!hit) return null;
    const view = /** @type {NodeView} */ (this.nodes.get(hit.object.userData.node));
    const local = hit.point.clone().applyMatrix4(_m.copy(view.group.matrixWorld).invert());
    const found = view.surface.project([local.x, local.y, local.z]);
    return {
      node: view.id,
      patch: found.patch[0],
      u: found.u[0],
      v: found.v[0],
      distance: found.distance[0] / view.diagonal,
      point: hit.point.toArray(),
    };
  }

  /**
   * Attach the gizmo to a node (null detaches).
   * @param {string | null} id
   * @param {"translate" | "rotate"} [mode]
   */
  select(id, mode = "translate") {
    this.selected = id;
    this.mode = mode;
    const view = id === null ? undefined : this.nodes.get(id);
    if (!view) {
      this.gizmo?.detach();
      this.render();
      return;
    }
    // The gizmo sits at the pivot: the node's centre, or the point picked for it (setPivot).
    const pivot = this.pivotOf(view);
    _m.copy(view.group.matrixWorld).multiply(new THREE.Matrix4().makeTranslation(pivot));
    _m.decompose(this.proxy.position, this.proxy.quaternion, this.proxy.scale);
    if (!this.gizmo) {
      this.loadGizmo(); // attaches it to the selection once loaded
      return;
    }
    this.gizmo.setMode(mode);
    this.gizmo.attach(this.proxy);
    this.render();
  }

  /**
   * The point the gizmo moves and turns a node about, in the node's frame: the one set with
   * setPivot for this node, else the centre of its bounding box.
   * @param {NodeView} view
   */
  pivotOf(view) {
    if (this.pivot && this.pivot.node === view.id) return this.pivot.local.clone();
    const geometry = view.mesh.geometry;
    if (!geometry.boundingBox) geometry.computeBoundingBox();
    return /** @type {THREE.Box3} */ (geometry.boundingBox).getCenter(new THREE.Vector3());
  }

  /**
   * Turn about a picked point of a node (world coordinates) instead of its centre; null: the
   * centre again.
   * @param {string | null} node
   * @param {number[] | null} world
   */
  setPivot(node, world) {
    const view = node === null ? undefined : this.nodes.get(node);
    this.pivot = view && world
      ? { node: view.id, local: new THREE.Vector3().fromArray(world).applyMatrix4(_m.copy(view.group.matrixWorld).invert()) }
      : null;
    if (this.selected !== null) this.select(this.selected, this.mode);
  }

  /**
   * The selected node's world matrix that puts its pivot where the gizmo is now (row-major).
   * @returns {number[]}
   */
  gizmoWorld() {
    const view = this.selected === null ? undefined : this.nodes.get(this.selected);
    this.proxy.updateMatrix();
    const m = this.proxy.matrix.clone();
    if (view) m.multiply(new THREE.Matrix4().makeTranslation(this.pivotOf(view).negate()));
    return rowsFromMatrix(m);
  }

  /**
   * Put the gizmo where it must be for the selected node's world matrix to be `world`.
   * @param {number[]} world row-major
   */
  setGizmoWorld(world) {
    const view = this.selected === null ? undefined : this.nodes.get(this.selected);
    const m = matrixFromRows(world);
    if (view) m.multiply(new THREE.Matrix4().makeTranslation(this.pivotOf(view)));
    m.decompose(this.proxy.position, this.proxy.quaternion, this.proxy.scale);
  }

  /** Load the gizmo (once); it then goes on the selected node, if there is one. */
  loadGizmo() {
    this.gizmoLoaded ??= import("three/addons/controls/TransformControls.js").then(({ TransformControls }) => {
      const gizmo = new TransformControls(this.camera, this.canvas);
      gizmo.addEventListener("dragging-changed", (e) => {
        this.orbit.enabled = !e.value;
        if (!e.value) this.onDragEnd?.();
      });
      gizmo.addEventListener("objectChange", () => this.onDrag?.());
      gizmo.addEventListener("change", () => this.render());
      this.scene.add(gizmo.getHelper());
      this.gizmo = gizmo;
      if (this.selected !== null) this.select(this.selected, this.mode);
    });
    this.gizmoLoaded.catch(() => (this.gizmoLoaded = null)); // tried again on the next select
    return this.gizmoLoaded;
  }

  /** Frame the camera on every model shown, from the front (world -y, the face in LPS) and a
   * little above; the page calls it as models arrive until the user moves the camera. */
  frameAll() {
    const box = new THREE.Box3();
    for (const view of this.nodes.values()) box.expandByObject(view.group);
    if (box.isEmpty()) return;
    const centre = box.getCenter(new THREE.Vector3());
    const radius = box.getSize(_v).length() / 2;
    const distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2));
    this.orbit.target.copy(centre);
    this.camera.position.copy(centre).add(new THREE.Vector3(0, -distance, 0.35 * distance));
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.orbit.update();
  }
}
