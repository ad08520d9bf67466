// What a click can mark: only what the user sees and may mark. A hidden node or one at opacity
// 0 is never hit; a node fainter than the click-through opacity (0.35 unless set, Models
// section) lets the click through to what is behind it, and so does a node the presenter
// locked (node.lock). Pins, incision points, measurement points, the pivot and the pointer
// others see all pick through here.

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {{node: string, patch: number, u: number, v: number, distance: number, point: number[]}} Hit
 */

/** Below this opacity a model lets clicks through, unless the user sets another. */
export const CLICK_THROUGH = 0.35;

/**
 * Whether clicks may land on a node of the shown scene now.
 * @param {App} app
 * @param {string} id
 */
export function pickable(app, id) {
  const node = app.shown?.nodes.get(id);
  if (!node || !node.visible || node.locked) return false;
  return node.opacity > 0 && node.opacity >= app.state.clickThrough;
}

/**
 * What a click at client pixel (x, y) would mark, or null.
 * @param {App} app
 * @param {number} x
 * @param {number} y
 * @returns {Hit | null}
 */
export function pickAt(app, x, y) {
  app.updateMatrices();
  app.viewer.scene.updateMatrixWorld();
  return app.viewer.pick(x, y, (id) => pickable(app, id));
}
