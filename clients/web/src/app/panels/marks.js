// Marks: the canvas tool (look, pin, incision, distance, angle, move pin, pivot), the text of
// the next pin, finishing a drawn incision, and the list of every mark: a click on one selects
// it and flies the camera to it; Edit changes a pin's or a measurement's text, or an incision's
// line (closed or open, or the line drawn since); Delete removes it. Who may change a mark is
// the welcome's permission table (editors only their own).

import { formatMeasurement, measurementValue } from "../measure.js";
import { $, el, fillIfChanged } from "../ui.js";

/** @typedef {import("../conference.js").App} App */

/** @type {import("../panels.js").PanelFactory} */
export function marksPanel(app) {
  for (const radio of document.querySelectorAll('input[name="tool"]')) {
    radio.addEventListener("change", (e) => app.api.setTool(/** @type {HTMLInputElement} */ (e.target).value));
  }
  $("incise-done").onclick = () => {
    const draft = app.draft;
    app.draft = [];
    app.requestRefresh();
    if (draft.length < 2) return;
    app.api.addIncision(draft[0].node, draft.map((p) => [p.patch, p.u, p.v])).catch(() => {});
  };
  /** @type {string | null} the mark being edited in the list */
  let editing = null;
  /** @type {string | null} its text as typed so far (the list is redrawn as the scene moves) */
  let typed = null;
  const update = () => {
    const scene = /** @type {import("../scene.js").Scene} */ (app.shown ?? app.scene);
    for (const radio of document.querySelectorAll('input[name="tool"]')) {
      const input = /** @type {HTMLInputElement} */ (radio);
      input.checked = input.value === app.state.tool;
    }
    const may = (/** @type {string} */ type, /** @type {string} */ author) =>
      app.editable && !app.replay && app.permissions.mayChange(app.role, type, { author, me: app.me });
    const drawnOn = app.draft.length >= 2 ? app.draft[0].node : null;
    /** @type {{id: string, text: string, by: string, kind: string, edit: boolean, remove: boolean, closed?: boolean, drawn?: boolean}[]} */
    const rows = [];
    for (const [id, a] of scene.annotations) {
      const text = a.kind === "note" ? a.text : `${a.kind} ${formatMeasurement(measurementValue(app, a))}${a.text ? ` ${a.text}` : ""}`;
      rows.push({ id, text, by: a.by, kind: "annotation", edit: may("annotation.edit", a.by), remove: may("annotation.remove", a.by) });
    }
    for (const [id, inc] of scene.incisions) {
      rows.push({
        id, text: `incision, ${inc.points.length} points${inc.closed ? ", closed" : ""}`, by: inc.by, kind: "incision",
        edit: may("incision.edit", inc.by), remove: may("incision.remove", inc.by), closed: inc.closed, drawn: drawnOn === inc.node,
      });
    }
    const key = JSON.stringify([rows, editing, app.selection, rows.map((r) => app.panels.nameOf(r.by))]);
    fillIfChanged($("annotations"), key, () => rows.map((r) => {
      const finish = () => {
        editing = null;
        typed = null;
        update();
      };
      /** @type {HTMLElement | null} */
      let editor = null;
      if (editing === r.id && r.kind === "annotation") {
        const old = /** @type {import("../scene.js").Annotation} */ (scene.annotations.get(r.id)).text;
        editor = textEditor(typed ?? old, (text) => (typed = text), (text) => {
          if (text !== null && text !== old) app.api.editAnnotation(r.id, { text }).catch(() => {});
          finish();
        });
      } else if (editing === r.id) {
        editor = incisionEditor(Boolean(r.closed), Boolean(r.drawn), (change) => {
          if (change === "close") app.api.editIncision(r.id, { closed: !r.closed }).catch(() => {});
          if (change === "redraw") {
            const points = app.draft.map((p) => [p.patch, p.u, p.v]);
            app.draft = [];
            app.api.editIncision(r.id, { points }).catch(() => {});
          }
          finish();
        });
      }
      return item(app, r.id, r.text, r.by, {
        edit: r.edit ? () => ((editing = r.id), (typed = null), update()) : null,
        remove: r.remove ? () => (r.kind === "annotation" ? app.api.removeAnnotation(r.id) : app.api.removeIncision(r.id)) : null,
        editor,
      });
    }));
  };
  return { update };
}

/**
 * One mark in the list: its text (a button: select and fly to it), its author, Edit, Delete.
 * @param {App} app
 * @param {string} id
 * @param {string} text
 * @param {string} by
 * @param {{edit: (() => void) | null, remove: (() => Promise<number>) | null, editor: HTMLElement | null}} actions
 */
function item(app, id, text, by, actions) {
  const go = el("button", { type: "button", className: "mark", textContent: text || "(no text)" });
  go.dataset.mark = id;
  go.onclick = () => app.selectMark(id, true);
  const row = el("div", { className: "row" }, go, el("span", { className: "muted" }, `(${app.panels.nameOf(by)})`));
  if (actions.edit) {
    const edit = el("button", { type: "button", textContent: "Edit" });
    edit.setAttribute("aria-label", `Edit ${text || id}`);
    edit.onclick = actions.edit;
    row.append(edit);
  }
  if (actions.remove) {
    const remove = actions.remove;
    const del = el("button", { type: "button", textContent: "Delete" });
    del.setAttribute("aria-label", `Delete ${text || id}`);
    del.onclick = () => remove().catch(() => {});
    row.append(del);
  }
  const li = el("li", { className: app.selection === id ? "selected" : "" }, row);
  if (actions.editor) li.append(actions.editor);
  return li;
}

/**
 * A text field to change a mark's text: Enter (or Save) commits, Escape cancels.
 * @param {string} text
 * @param {(text: string) => void} typing
 * @param {(text: string | null) => void} done
 */
function textEditor(text, typing, done) {
  const field = el("input", { type: "text", value: text, maxLength: 2000 });
  field.setAttribute("aria-label", "New text");
  field.oninput = () => typing(field.value);
  const save = el("button", { type: "button", textContent: "Save" });
  save.onclick = () => done(field.value);
  field.onkeydown = (/** @type {KeyboardEvent} */ e) => {
    if (e.key === "Enter") done(field.value);
    if (e.key === "Escape") done(null);
  };
  queueMicrotask(() => field.focus());
  return el("div", { className: "row" }, field, save);
}

/**
 * What to change about an incision: open or close its loop, or take the line drawn since.
 * @param {boolean} closed
 * @param {boolean} drawn a line of two points or more is being drawn on its model
 * @param {(change: "close" | "redraw" | null) => void} done
 */
function incisionEditor(closed, drawn, done) {
  const close = el("button", { type: "button", textContent: closed ? "Open the loop" : "Close the loop" });
  close.onclick = () => done("close");
  const redraw = el("button", { type: "button", textContent: "Use the line drawn", disabled: !drawn });
  redraw.onclick = () => done("redraw");
  const cancel = el("button", { type: "button", textContent: "Cancel" });
  cancel.onclick = () => done(null);
  return el("div", { className: "row" }, close, redraw, cancel);
}

/**
 * The text of the next pin or measurement (the Marks section's field).
 * @param {string} [fallback]
 */
export const pinText = (fallback = "Note") => $("note").value.trim() || fallback;
