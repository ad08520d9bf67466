// The canvas: a click (not a drag) does what the Marks tool says: pin a note, add a point to
// the incision being drawn, place the points of a distance or an angle, move the selected pin,
// set the gizmo's pivot, or put a motion trail on the point. Clicks only land on what
// picking.js allows (visible, opaque enough, not locked). The pointer's place on the surface
// goes to the others, and leaves them when the mouse leaves the view. Ctrl+Z / Ctrl+Shift+Z (or
// Ctrl+Y) undo and redo this page's edits.

import { ANNOTATION_KINDS } from "./scene.js";
import { pinText } from "./panels/marks.js";
import { nextTrail } from "./panels/trails.js";
import { pickAt } from "./picking.js";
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
  /** Whether the others see this page's pointer on a surface now. */
  let shown = false;
  let down = { x: 0, y: 0 };
  canvas.addEventListener("pointerdown", (e) => (down = { x: e.clientX, y: e.clientY }));
  canvas.addEventListener("pointerup", (e) => {
    if (Math.hypot(e.clientX - down.x, e.clientY - down.y) > CLICK_SLOP || app.viewer.gizmo?.dragging) return;
    click(app, e.clientX, e.clientY);
  });
  const send = (/** @type {[string, number, number, number] | null} */ anchor) => {
    if (anchor === null && !shown) return;
    shown = anchor !== null;
    app.conn.ephemeral({ kind: "pointer", anchor });
  };
  const pointer = throttle(POINTER_EVERY_MS, () => {
    if (last === null) return; // left meanwhile: already withdrawn
    const hit = pickAt(app, last.x, last.y);
    send(hit ? [hit.node, hit.patch, hit.u, hit.v] : null);
  });
  canvas.addEventListener("pointermove", (e) => {
    last = { x: e.clientX, y: e.clientY };
    pointer();
  });
  const leave = () => {
    last = null;
    send(null);
  };
  canvas.addEventListener("pointerleave", leave);
  window.addEventListener("blur", leave);
  document.addEventListener("keydown", (e) => {
    const target = /** @type {HTMLElement} */ (e.target);
    const typing = /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName) && target.getAttribute("type") !== "range";
    if (!(e.ctrlKey || e.metaKey) || typing) return; // text fields keep their own undo
    const key = e.key.toLowerCase();
    if (key === "z" || key === "y") {
      e.preventDefault();
      const redo = key === "y" || e.shiftKey;
      (redo ? app.api.redo() : app.api.undo()).catch(() => {});
    }
  });
}

/**
 * @param {App} app
 * @param {number} x client pixels
 * @param {number} y
 */
function click(app, x, y) {
  const tool = app.state.tool;
  if (tool === "orbit" || !app.editable) return;
  const hit = pickAt(app, x, y);
  if (!hit) return;
  const anchor = /** @type {[string, number, number, number]} */ ([hit.node, hit.patch, hit.u, hit.v]);
  if (tool === "annotate") {
    app.api.annotate(...anchor, pinText()).catch(() => {});
  } else if (tool === "place") {
    if (app.selection && app.scene?.annotations.get(app.selection)?.kind === "note") {
      app.api.editAnnotation(app.selection, { anchor }).catch(() => {});
    }
  } else if (tool === "pivot") {
    app.api.setPivot(hit.node, hit.point);
  } else if (tool === "distance" || tool === "angle") {
    app.draft.push(hit);
    if (app.draft.length === ANNOTATION_KINDS[tool] + 1) {
      const anchors = app.draft.map((p) => /** @type {[string, number, number, number]} */ ([p.node, p.patch, p.u, p.v]));
      app.draft = [];
      app.api.measure(tool, anchors, pinText("")).catch(() => {});
    }
    app.requestRefresh();
  } else if (tool === "trail") {
    const { name, color } = nextTrail(/** @type {import("./scene.js").Scene} */ (app.scene));
    app.trails.pick(hit, name, color)?.catch(() => {});
  } else {
    if (app.draft.length && app.draft[0].node !== hit.node) app.draft = [];
    app.draft.push(hit);
    app.requestRefresh();
  }
}
