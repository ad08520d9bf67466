// The canvas: a click (not a drag) pins a note or adds a point to the incision being drawn,
// depending on the Marks tool; the pointer's place on the surface goes to the others.

import { pinText } from "./panels/marks.js";
import { throttle } from "./ui.js";

/** @typedef {import("./conference.js").App} App */

/** Pixels a press may move and still count as a click (farther is an orbit drag). */
const CLICK_SLOP = 4;
const POINTER_EVERY_MS = 60;

/** @param {App} app */
export function wireCanvas(app) {
  const canvas = app.viewer.canvas;
  /** @type {{x: number, y: number} | null} last pointer position on the canvas */
  let last = null;
  let down = { x: 0, y: 0 };
  canvas.addEventListener("pointerdown", (e) => (down = { x: e.clientX, y: e.clientY }));
  canvas.addEventListener("pointerup", (e) => {
    if (Math.hypot(e.clientX - down.x, e.clientY - down.y) > CLICK_SLOP || app.viewer.gizmo?.dragging) return;
    click(app, e.clientX, e.clientY);
  });
  const pointer = throttle(POINTER_EVERY_MS, () => {
    const hit = last ? app.viewer.pick(last.x, last.y) : null;
    app.conn.ephemeral({ kind: "pointer", anchor: hit ? [hit.node, hit.patch, hit.u, hit.v] : null });
  });
  canvas.addEventListener("pointermove", (e) => {
    last = { x: e.clientX, y: e.clientY };
    pointer();
  });
}

/**
 * @param {App} app
 * @param {number} x client pixels
 * @param {number} y
 */
function click(app, x, y) {
  if (app.state.tool === "orbit") return;
  const hit = app.viewer.pick(x, y);
  if (!hit) return;
  if (app.state.tool === "annotate") {
    app.api.annotate(hit.node, hit.patch, hit.u, hit.v, pinText()).catch(() => {});
  } else {
    if (app.draft.length && app.draft[0].node !== hit.node) app.draft = [];
    app.draft.push(hit);
    app.overlays.update();
  }
}
