// Models: the shown scene's nodes (visible, opacity, which one the gizmo edits) and the gizmo.

import { $, el, fill } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function modelsPanel(app) {
  const gizmo = (/** @type {string | null} */ mode) => {
    app.state.gizmo = mode;
    app.viewer.select(mode ? (app.selected ?? [...app.viewer.nodes.keys()][0] ?? null) : null, /** @type {any} */ (mode ?? "translate"));
    if (mode && app.permissions.leads(app.role)) app.conn.ephemeral({ kind: "follow", on: true });
  };
  $("gizmo-move").onclick = () => gizmo("translate");
  $("gizmo-rotate").onclick = () => gizmo("rotate");
  $("gizmo-off").onclick = () => gizmo(null);
  return {
    update() {
      const scene = /** @type {import("../scene.js").Scene} */ (app.shown ?? app.scene);
      fill($("nodes"), [...scene.nodes].map(([id, node]) => {
        const visible = el("input", { type: "checkbox", checked: node.visible, className: "edit", title: "visible" });
        visible.dataset.op = "node.visibility";
        visible.onchange = () => app.api.setVisible(id, visible.checked).catch(() => app.panels.update());
        const opacity = el("input", { type: "range", min: "0", max: "1", step: "0.05", value: String(node.opacity), className: "edit", title: "opacity" });
        opacity.dataset.op = "node.opacity";
        opacity.onchange = () => app.api.setOpacity(id, Number(opacity.value)).catch(() => app.panels.update());
        const pick = el("input", { type: "radio", name: "selected", checked: app.selected === id, className: "edit", title: "gizmo on this model" });
        pick.dataset.op = "node.transform";
        pick.onchange = () => {
          app.selected = id;
          app.viewer.select(app.state.gizmo ? id : null, /** @type {any} */ (app.state.gizmo ?? "translate"));
        };
        return el("li", {}, el("div", { className: "row" }, pick, visible, node.name || id, opacity));
      }));
    },
  };
}
