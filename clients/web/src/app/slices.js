// The shown slice planes of the scene's volumes, as textured quads at their world position
// (optypes/volumes.js slicePlacement, from the volume's affine), inside the models
// reconstructed from the same volume.
//
// Each plane's image is `GET /api/volumes/{sha}/slices/{axis}/{index}?window=&level=`, an 8-bit
// grey PNG the server renders once and every client caches (immutable). A plane keeps showing
// its last image until the new one has loaded, fetches at most one image at a time (a slider
// dragged through fifty slices costs a few requests, the last one always), and disposes every
// texture and geometry it replaces.

import * as THREE from "three";

import { AXES, indexAxis, sliceCorners, slicePlacement, volumesOf } from "./optypes/volumes.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./optypes/volumes.js").SceneVolume} SceneVolume
 * @typedef {object} PlaneView
 * @property {THREE.Mesh} mesh
 * @property {string} shownKey  the image (url) on the quad, "" before the first one loads
 * @property {string} wantedKey  the image the scene asks for now
 * @property {string} placedKey  the placement the quad's geometry has
 * @property {boolean} loading
 */

/** @param {string} sha @param {string} axis @param {import("./optypes/volumes.js").Slice} s */
const imageUrl = (sha, axis, s) =>
  `/api/volumes/${sha}/slices/${axis}/${s.index}?window=${s.window}&level=${s.level}`;

export class SlicePlanes {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, PlaneView>} "volume/axis" -> view */
    this.planes = new Map();
    this.group = new THREE.Group();
    app.viewer.scene.add(this.group);
    /** Images fetched so far (for tests and the bench). */
    this.fetched = 0;
  }

  /** Bring the planes in line with the live scene (called after every scene change). */
  update() {
    const scene = this.app.scene;
    const wanted = new Set();
    for (const [id, volume] of scene ? volumesOf(scene) : []) {
      for (const axis of AXES) {
        const slice = volume.slices[axis];
        if (!slice.shown) continue;
        const key = `${id}/${axis}`;
        wanted.add(key);
        this.show(key, volume, axis);
      }
    }
    for (const key of [...this.planes.keys()]) if (!wanted.has(key)) this.remove(key);
    this.app.viewer.render();
  }

  /**
   * @param {string} key
   * @param {SceneVolume} volume
   * @param {string} axis
   */
  show(key, volume, axis) {
    let view = this.planes.get(key);
    if (!view) {
      const material = new THREE.MeshBasicMaterial({ side: THREE.DoubleSide, toneMapped: false, color: 0x000000 });
      const mesh = new THREE.Mesh(new THREE.BufferGeometry(), material);
      mesh.userData.slice = key;
      this.group.add(mesh);
      view = { mesh, shownKey: "", wantedKey: "", placedKey: "", loading: false };
      this.planes.set(key, view);
    }
    const slice = volume.slices[axis];
    const placed = `${volume.data}/${axis}/${slice.index}`;
    if (view.placedKey !== placed) {
      view.placedKey = placed;
      view.mesh.geometry.dispose();
      view.mesh.geometry = quad(slicePlacement(volume.affine, volume.shape, indexAxis(volume, axis), slice.index));
    }
    view.wantedKey = imageUrl(volume.data, axis, slice);
    this.load(key, view);
  }

  /**
   * Fetch the wanted image unless one is on its way; when it arrives, fetch again if the
   * scene moved on meanwhile.
   * @param {string} key
   * @param {PlaneView} view
   */
  load(key, view) {
    if (view.loading || view.shownKey === view.wantedKey) return;
    view.loading = true;
    const url = view.wantedKey;
    fetch(url, this.app.auth)
      .then((r) => {
        if (!r.ok) throw new Error(`slice image: HTTP ${r.status}`);
        return r.blob();
      })
      .then((blob) => createImageBitmap(blob))
      .then((bitmap) => {
        this.fetched += 1;
        if (this.planes.get(key) !== view) return bitmap.close(); // removed meanwhile
        const texture = new THREE.Texture(bitmap);
        texture.flipY = false; // uv (0, 0) is the image's top-left pixel (see quad)
        texture.colorSpace = THREE.SRGBColorSpace;
        texture.minFilter = THREE.LinearFilter;
        texture.generateMipmaps = false;
        texture.needsUpdate = true;
        const material = /** @type {THREE.MeshBasicMaterial} */ (view.mesh.material);
        disposeMap(material);
        material.map = texture;
        material.color.set(0xffffff);
        material.needsUpdate = true;
        view.shownKey = url;
        this.app.viewer.render();
      })
      .catch((err) => console.warn(String(err)))
      .finally(() => {
        view.loading = false;
        if (this.planes.get(key) === view && view.shownKey !== view.wantedKey) this.load(key, view);
      });
  }

  /** @param {string} key */
  remove(key) {
    const view = this.planes.get(key);
    if (!view) return;
    this.planes.delete(key);
    this.group.remove(view.mesh);
    view.mesh.geometry.dispose();
    const material = /** @type {THREE.MeshBasicMaterial} */ (view.mesh.material);
    disposeMap(material);
    material.dispose();
  }

  /**
   * Whether a shown plane displays the image the scene asks for.
   * @param {string} volume @param {string} axis
   */
  loaded(volume, axis) {
    const view = this.planes.get(`${volume}/${axis}`);
    return Boolean(view && view.shownKey && view.shownKey === view.wantedKey);
  }
}

/** @param {THREE.MeshBasicMaterial} material */
function disposeMap(material) {
  const map = material.map;
  if (!map) return;
  /** @type {ImageBitmap} */ (map.image)?.close?.();
  map.dispose();
  material.map = null;
}

/**
 * The quad of a slice image: its four outer corners, uv (0, 0) at the top-left pixel (the
 * texture is not flipped), two triangles.
 * @param {ReturnType<typeof slicePlacement>} placement
 */
function quad(placement) {
  const corners = sliceCorners(placement); // top-left, top-right, bottom-right, bottom-left
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(corners.flat()), 3));
  geometry.setAttribute("uv", new THREE.BufferAttribute(new Float32Array([0, 0, 1, 0, 1, 1, 0, 1]), 2));
  geometry.setIndex([0, 1, 2, 0, 2, 3]);
  geometry.computeBoundingSphere();
  return geometry;
}
