// Marks: the canvas tool (look, pin, incision), the pin text, finishing a drawn incision, and
// the list of annotations.

import { $, el, fill } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function marksPanel(app) {
  for (const radio of document.querySelectorAll('input[name="tool"]')) {
    radio.addEventListener("change", (e) => (app.state.tool = /** @type {HTMLInputElement} */ (e.target).value));
  }
  $("incise-done").onclick = () => {
    const draft = app.draft;
    app.draft = [];
    app.overlays.update();
    if (draft.length < 2) return;
    app.api.addIncision(draft[0].node, draft.map((p) => [p.patch, p.u, p.v])).catch(() => {});
  };
  return {
    update() {
      const scene = /** @type {import("../scene.js").Scene} */ (app.shown ?? app.scene);
      fill($("annotations"), [...scene.annotations.values()].map((a) =>
        el("li", {}, a.text, el("span", { className: "muted" }, ` (${app.panels.nameOf(a.by)})`))));
    },
  };
}

/** The text of the next pin (the Marks section's field). */
export const pinText = () => $("note").value.trim() || "Note";
