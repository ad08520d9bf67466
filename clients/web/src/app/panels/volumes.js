// Slices: for each volume of the scene, a plane per anatomical axis (shown or not, and a slider
// through its slices), the window/level presets, the skin's opacity beside them, and, for the
// host, reconstructing a structure of the volume into the session with the job's progress.
//
// A slider streams `volume.slice` while it is dragged, at most every SLIDE_MS (every client
// follows the presenter's plane as it moves), and once more on release. Each control names the
// op it sends (data-op), which enables it for the roles the welcome's permissions allow.

import { AXES, indexAxis, volumesOf } from "../optypes/volumes.js";
import { $, el, fill, toast } from "../ui.js";

/** Milliseconds between two `volume.slice` ops while a slider is dragged. */
const SLIDE_MS = 150;
/** Milliseconds between two polls of a reconstruction job. */
const POLL_MS = 400;

/**
 * @typedef {import("../optypes/volumes.js").SceneVolume} SceneVolume
 * @typedef {import("../conference.js").App} App
 */

/** The node whose opacity the section offers: the one called skin, if any.
 * @param {import("../scene.js").Scene} scene */
const skinOf = (scene) => [...scene.nodes].find(([id, n]) => /skin/i.test(id) || /skin/i.test(n.name)) ?? null;

/** @type {import("../panels.js").PanelFactory} */
export function volumesPanel(app) {
  const section = $("volumes-section");
  /** Sliders being dragged: their value wins over the scene's until released. */
  const dragging = new Set();
  /** @type {Map<string, number>} last send time of each slider */
  const sent = new Map();
  /** @type {string} text of the host's reconstruction job */
  let jobText = "";

  /**
   * @param {string} id @param {string} axis @param {number} index
   */
  const slide = (id, axis, index, final = false) => {
    const key = `${id}/${axis}`;
    const now = performance.now();
    if (!final && now - (sent.get(key) ?? -Infinity) < SLIDE_MS) return;
    sent.set(key, now);
    app.api.showSlice(id, axis, index).catch(() => app.panels.update());
  };

  /** @param {string} id @param {SceneVolume} volume */
  const reconstruct = async (id, volume) => {
    const how = /** @type {HTMLSelectElement} */ ($(`rec-how-${id}`)).value;
    const threshold = Number(/** @type {HTMLInputElement} */ ($(`rec-level-${id}`)).value);
    const body = how === "threshold" ? { threshold } : { preset: how };
    const node = `${how === "threshold" ? "level" : how}-${Date.now().toString(36)}`;
    const name = how === "threshold" ? `Level ${threshold}` : how[0].toUpperCase() + how.slice(1);
    const headers = { ...app.auth.headers, "Content-Type": "application/json" };
    const r = await fetch(`/api/volumes/${volume.data}/reconstruct`, {
      method: "POST",
      headers,
      body: JSON.stringify({ node, name, ...body }),
    });
    let job = await r.json();
    if (!r.ok) throw Object.assign(new Error(job.message), { code: job.error });
    while (job.state === "queued" || job.state === "running") {
      jobText = `${job.stage} ${Math.round(100 * job.progress)} %`;
      app.panels.update();
      await new Promise((resolve) => setTimeout(resolve, POLL_MS));
      job = { ...job, ...(await (await fetch(`/api/jobs/${job.job}`, app.auth)).json()) };
    }
    jobText = job.state === "done" ? `${name}: added` : `failed: ${job.error}`;
    app.panels.update();
  };

  /**
   * @param {string} id
   * @param {SceneVolume} volume
   */
  const volumeItem = (id, volume) => {
    const rows = AXES.map((axis) => {
      const slice = volume.slices[axis];
      const count = volume.shape[indexAxis(volume, axis)];
      const shown = el("input", { type: "checkbox", checked: slice.shown, title: `show the ${axis} plane` });
      shown.dataset.op = "volume.slice";
      shown.onchange = () =>
        (shown.checked ? app.api.showSlice(id, axis, slice.index) : app.api.hideSlice(id, axis)).catch(() => app.panels.update());
      const key = `${id}/${axis}`;
      const range = el("input", {
        type: "range", min: "0", max: String(count - 1), step: "1", value: String(slice.index),
        title: `${axis} slice`, id: `slice-${id}-${axis}`,
      });
      range.dataset.op = "volume.slice";
      const label = el("span", { className: "muted count" }, `${slice.index + 1}/${count}`);
      range.oninput = () => {
        dragging.add(key);
        label.textContent = `${Number(range.value) + 1}/${count}`;
        slide(id, axis, Number(range.value));
      };
      range.onchange = () => {
        dragging.delete(key);
        slide(id, axis, Number(range.value), true);
      };
      return el("div", { className: "row slice" }, shown, el("span", { className: "axis" }, axis), range, label);
    });
    const axial = volume.slices.axial;
    /** @type {[string, [number, number]][]} */
    const choices = [...volume.presets, ["default", volume.defaultWindow]];
    const presets = choices.map(([name, [window, level]]) => {
      const button = el("button", { type: "button", title: `window ${window}, level ${level}` }, name.replace("_", " "));
      button.dataset.op = "volume.window";
      button.onclick = () => app.api.setWindow(id, window, level).catch(() => {});
      return button;
    });
    const windowText = el("span", { className: "muted" }, `W ${round(axial.window)} / L ${round(axial.level)}`);
    const items = [el("b", {}, volume.name || id), ...rows, el("div", { className: "row" }, ...presets, windowText)];
    const skin = app.scene && skinOf(app.scene);
    if (skin) {
      const [node, props] = skin;
      const opacity = el("input", { type: "range", min: "0", max: "1", step: "0.05", value: String(props.opacity), className: "edit", title: "skin opacity" });
      opacity.dataset.op = "node.opacity";
      opacity.onchange = () => app.api.setOpacity(node, Number(opacity.value)).catch(() => app.panels.update());
      items.push(el("div", { className: "row" }, el("span", {}, `${props.name || node} opacity`), opacity));
    }
    // A reconstruction ends in the requester's node.add: offered to those who may send one.
    if (app.permissions.mayApply(app.role, "node.add")) {
      const how = el("select", { id: `rec-how-${id}` },
        el("option", { value: "bone" }, "bone"), el("option", { value: "skin" }, "skin"),
        el("option", { value: "threshold" }, "threshold"));
      const level = el("input", { id: `rec-level-${id}`, type: "number", value: String(round(axial.level)), title: "iso level" });
      const go = el("button", { type: "button" }, "Reconstruct");
      for (const control of [how, level, go]) control.dataset.op = "node.add";
      go.onclick = () => reconstruct(id, volume).catch((err) => {
        jobText = "";
        toast(err.message ?? String(err));
        app.panels.update();
      });
      items.push(el("div", { className: "row" }, how, level, go, el("span", { className: "muted", id: `rec-job-${id}` }, jobText)));
    }
    return el("li", {}, ...items);
  };

  return {
    update() {
      const scene = app.scene;
      const table = scene ? volumesOf(scene) : new Map();
      section.hidden = table.size === 0;
      if (!table.size) return;
      // A slider being dragged keeps its element (rebuilding it would end the drag).
      if (dragging.size) return;
      fill($("volumes"), [...table].map(([id, volume]) => volumeItem(id, volume)));
    },
  };
}

/** @param {number} x */
const round = (x) => Math.round(x * 100) / 100;
