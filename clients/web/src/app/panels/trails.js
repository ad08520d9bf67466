// Trails: the motion trails of the shown scene (a colour, a name, the node it follows), the
// name of the next one, and removal; the canvas tool "Trail" (in this section) puts a trail on
// the picked surface point (input.js, trails.js).

import { trailsOf } from "../optypes/motion.js";
import { $, el, fill } from "../ui.js";

/** Colours of new trails, in turn. */
export const TRAIL_COLORS = [
  [1.0, 0.78, 0.1],
  [0.3, 0.8, 1.0],
  [1.0, 0.4, 0.7],
  [0.55, 1.0, 0.45],
];

/** @param {number[]} rgb */
const css = (rgb) => `rgb(${rgb.map((c) => Math.round(255 * c)).join(",")})`;

/** @type {import("../panels.js").PanelFactory} */
export function trailsPanel(app) {
  return {
    update() {
      const scene = /** @type {import("../scene.js").Scene} */ (app.shown ?? app.scene);
      const trails = trailsOf(scene);
      $("trails-section").hidden = trails.size === 0 && !app.panels.may("trail.add");
      fill($("trails"), [...trails].map(([id, trail]) => {
        const swatch = el("span", { className: "swatch", title: trail.color.map((c) => c.toFixed(2)).join(", ") });
        swatch.style.background = css(trail.color);
        const node = scene.nodes.get(trail.node);
        const remove = el("button", { type: "button", className: "edit", title: "remove this trail" }, "×");
        remove.dataset.op = "trail.remove";
        remove.onclick = () => app.api.removeTrail(id).catch(() => {});
        return el("li", {}, el("div", { className: "row" }, swatch, trail.name || id,
          el("span", { className: "muted" }, ` on ${node?.name || trail.node}`), remove));
      }));
    },
  };
}

/** The name and colour of the next trail (the section's field; colours in turn). */
export function nextTrail(/** @type {import("../scene.js").Scene} */ scene) {
  const count = trailsOf(scene).size;
  return {
    name: $("trail-name").value.trim() || `Point ${count + 1}`,
    color: TRAIL_COLORS[count % TRAIL_COLORS.length],
  };
}
