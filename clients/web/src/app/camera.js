// Moving the camera on request: the standard anatomical views, flying to a mark, and the
// view that frames everything (reset view). Directions are DICOM patient coordinates (LPS: +x
// towards the patient's left, +y posterior, +z superior), in which the volume reconstructions
// are; the superior and inferior views put anterior at the top of the screen.

import * as THREE from "three";

/** @typedef {import("./conference.js").App} App */

/** View name -> direction from the target to the eye (the up vector stays +z). */
export const VIEWS = {
  anterior: [0, -1, 0],
  posterior: [0, 1, 0],
  left: [1, 0, 0],
  right: [-1, 0, 0],
  // A hair off the axis, so that the orbit's up (+z) gives anterior at the top.
  superior: [0, 1e-3, 1],
  inferior: [0, -1e-3, -1],
};

/** Milliseconds of a fly-to. */
const FLIGHT_MS = 350;

/**
 * Everything shown: centre and radius of its bounding box (world), or null.
 * @param {App} app
 */
function extent(app) {
  const box = new THREE.Box3();
  for (const view of app.viewer.nodes.values()) if (view.group.visible) box.expandByObject(view.group);
  if (box.isEmpty()) return null;
  return { centre: box.getCenter(new THREE.Vector3()), radius: box.getSize(new THREE.Vector3()).length() / 2 };
}

/**
 * Move the camera (streamed when presenting, as an orbit would be).
 * @param {App} app
 * @param {THREE.Vector3} eye
 * @param {THREE.Vector3} target
 */
function place(app, eye, target) {
  const { camera, orbit } = app.viewer;
  app.viewer.framed = true; // a view chosen here: models that load later do not re-frame it
  camera.position.copy(eye);
  camera.up.set(0, 0, 1);
  orbit.target.copy(target);
  orbit.update();
}

/**
 * A standard view of everything shown.
 * @param {App} app
 * @param {keyof typeof VIEWS} name
 */
export function standardView(app, name) {
  const all = extent(app);
  const dir = VIEWS[name];
  if (!all || !dir) return false;
  const distance = all.radius / Math.sin(THREE.MathUtils.degToRad(app.viewer.camera.fov / 2));
  const eye = new THREE.Vector3(...dir).normalize().multiplyScalar(distance).add(all.centre);
  place(app, eye, all.centre);
  return true;
}

/**
 * Reset the view: everything framed from the front and a little above (as on arrival).
 * @param {App} app
 */
export function resetView(app) {
  app.viewer.frameAll();
  app.viewer.render();
}

/**
 * Fly the camera to a world point: the target moves there and the eye keeps its direction, at
 * `distance` from it, over FLIGHT_MS.
 * @param {App} app
 * @param {THREE.Vector3} point
 * @param {number} distance
 * @returns {Promise<void>} when it has arrived
 */
export function flyTo(app, point, distance) {
  const { camera, orbit } = app.viewer;
  const fromTarget = orbit.target.clone();
  const fromEye = camera.position.clone();
  const direction = fromEye.clone().sub(fromTarget).normalize();
  const toEye = point.clone().addScaledVector(direction, distance);
  const start = performance.now();
  return new Promise((resolve) => {
    const step = () => {
      const s = Math.min(1, (performance.now() - start) / FLIGHT_MS);
      const e = s * s * (3 - 2 * s);
      place(app, fromEye.clone().lerp(toEye, e), fromTarget.clone().lerp(point, e));
      if (s < 1) requestAnimationFrame(step);
      else resolve();
    };
    requestAnimationFrame(step);
  });
}
