// Models: the shown scene's nodes (visible, opacity with its value, locked against clicks,
// which one the gizmo edits), the gizmo (at the model's centre or a picked pivot), "reset
// model", and the opacity below which clicks pass through a model (this page's setting).

import { $, el, fillIfChanged } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function modelsPanel(app) {
  const gizmo = (/** @type {string | null} */ mode) => {
    app.state.gizmo = mode;
    app.viewer.select(mode ? (app.selected ?? [...app.viewer.nodes.keys()][0] ?? null) : null, /** @type {any} */ (mode ?? "translate"));
  };
  $("gizmo-move").onclick = () => gizmo("translate");
  $("gizmo-rotate").onclick = () => gizmo("rotate");
  $("gizmo-off").onclick = () => gizmo(null);
  $("pivot-centre").onclick = () => app.api.setPivot(null, null);
  $("reset-model").onclick = () => app.api.resetModel(app.selected ?? undefined).catch(() => {});
  /** @type {string | null} node whose opacity slider the pointer holds */
  let held = null;
  window.addEventListener("pointerup", () => (held = null));
  const through = $("click-through");
  through.onchange = () => {
    const value = Number(through.value);
    if (Number.isFinite(value) && value >= 0 && value <= 1) app.api.setClickThrough(value);
    else through.value = String(app.state.clickThrough);
  };
  return {
    update() {
      const scene = /** @type {import("../scene.js").Scene} */ (app.shown ?? app.scene);
      if (document.activeElement !== through) through.value = String(app.state.clickThrough);
      // A slider held down keeps its place (the list is redrawn when its op lands); every
      // other control shows the committed value.
      if (held !== null && scene.nodes.has(held)) return;
      const key = JSON.stringify([app.selected, [...scene.nodes].map(([id, n]) => [id, n.name, n.visible, n.opacity, n.locked])]);
      fillIfChanged($("nodes"), key, () => [...scene.nodes].map(([id, node]) => {
        const name = node.name || id;
        const visible = el("input", { type: "checkbox", checked: node.visible, className: "edit" });
        visible.dataset.op = "node.visibility";
        visible.setAttribute("aria-label", `Show ${name}`);
        visible.onchange = () => app.api.setVisible(id, visible.checked).catch(() => app.panels.update());
        const opacity = el("input", { type: "range", min: "0", max: "1", step: "0.05", value: String(node.opacity), className: "edit" });
        opacity.dataset.op = "node.opacity";
        opacity.dataset.node = id;
        opacity.setAttribute("aria-label", `Opacity of ${name}`);
        const shown = el("output", { textContent: node.opacity.toFixed(2) });
        shown.dataset.node = id;
        opacity.onpointerdown = () => (held = id);
        opacity.oninput = () => (shown.textContent = Number(opacity.value).toFixed(2));
        opacity.onchange = () => app.api.setOpacity(id, Number(opacity.value)).catch(() => app.panels.update());
        const lock = el("input", { type: "checkbox", checked: node.locked, className: "edit" });
        lock.dataset.op = "node.lock";
        lock.setAttribute("aria-label", `Lock ${name} against clicks`);
        lock.onchange = () => app.api.setLock(id, lock.checked).catch(() => app.panels.update());
        const pick = el("input", { type: "radio", name: "selected", checked: app.selected === id, className: "edit" });
        pick.dataset.op = "node.transform";
        pick.setAttribute("aria-label", `Gizmo on ${name}`);
        pick.onchange = () => {
          app.selected = id;
          app.viewer.select(app.state.gizmo ? id : null, /** @type {any} */ (app.state.gizmo ?? "translate"));
        };
        return el("li", {},
          el("div", { className: "row" }, pick, visible, el("span", {}, name), opacity, shown,
            el("label", { title: "locked: clicks pass through" }, lock, "lock")));
      }));
    },
  };
}
