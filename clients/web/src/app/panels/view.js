// View: the standard anatomical views and "reset view" (camera.js), undo and redo of this
// page's edits (the buttons over the view; Ctrl+Z / Ctrl+Shift+Z in input.js), the scale bar,
// kept to the camera every frame, and the Panel button that opens the side panel as a drawer on
// narrow windows (app.css).

import { VIEWS } from "../camera.js";
import { scaleBar } from "../measure.js";
import { $ } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function viewPanel(app) {
  for (const button of document.querySelectorAll("[data-view]")) {
    const name = /** @type {keyof typeof VIEWS} */ (/** @type {HTMLElement} */ (button).dataset.view);
    /** @type {HTMLButtonElement} */ (button).onclick = () => app.api.view(name);
  }
  $("reset-view").onclick = () => app.api.resetView();
  const toggle = $("panel-toggle");
  toggle.onclick = () => {
    const open = document.body.classList.toggle("panel-open");
    toggle.setAttribute("aria-expanded", String(open));
    if (open) /** @type {HTMLElement | null} */ ($("side").querySelector("button, input, select"))?.focus();
  };
  $("undo").onclick = () => app.api.undo().catch(() => {});
  $("redo").onclick = () => app.api.redo().catch(() => {});
  const buttons = () => {
    const { done, undone } = app.history;
    const undo = $("undo");
    const redo = $("redo");
    undo.disabled = !app.editable || done.length === 0;
    redo.disabled = !app.editable || undone.length === 0;
    undo.title = done.length ? `Undo ${done[done.length - 1].label} (Ctrl+Z)` : "Nothing to undo";
    redo.title = undone.length ? `Redo ${undone[undone.length - 1].label} (Ctrl+Shift+Z)` : "Nothing to redo";
  };
  app.history.onChange = buttons;
  let shownBar = "";
  return {
    update: buttons,
    frame() {
      const bar = scaleBar(app);
      const key = bar ? `${bar.length}|${bar.pixels.toFixed(1)}|${bar.units}` : "";
      if (key === shownBar) return;
      shownBar = key;
      $("scalebar").hidden = !bar;
      if (!bar) return;
      $("scalebar-bar").style.width = `${bar.pixels.toFixed(1)}px`;
      $("scalebar-text").textContent = `${bar.length} ${bar.units}`;
    },
  };
}
