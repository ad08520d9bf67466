// The side panel: one section per module under panels/, each mounted once with the app. To add
// a section, write panels/NAME.js (a PanelFactory), give it a <section> in index.html and list
// it in PANELS below. A section redraws in `update` (after the scene or the people changed, at
// most once per frame) and, if it follows the timeline or the camera, in `frame` (with every
// matrix update: each rendered frame). A control that sends an op names it (data-op); it is
// enabled when the role may send it (the welcome's permissions) and the page is live and
// synced, and content edits (class "edit") never in a replay session.

import { chatPanel } from "./panels/chat.js";
import { lessonPanel } from "./panels/lesson.js";
import { marksPanel } from "./panels/marks.js";
import { modelsPanel } from "./panels/models.js";
import { peoplePanel } from "./panels/people.js";
import { playbackPanel } from "./panels/playback.js";
import { trailsPanel } from "./panels/trails.js";
import { volumesPanel } from "./panels/volumes.js";
import { viewPanel } from "./panels/view.js";
import { $, enableControls } from "./ui.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {object} Panel
 * @property {() => void} [update]  redraw from the scene, the people and the role
 * @property {() => void} [frame]  follow the timeline and the camera (every matrix update)
 * @typedef {(app: App) => Panel} PanelFactory  finds its section's elements, wires its controls
 */

/** @type {PanelFactory[]} in the order of index.html */
const PANELS = [
  viewPanel,
  modelsPanel,
  lessonPanel,
  volumesPanel,
  playbackPanel,
  marksPanel,
  trailsPanel,
  peoplePanel,
  chatPanel,
];

export class Panels {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    this.panels = PANELS.map((make) => make(app));
  }

  /**
   * Whether this page may send an op from `control` now.
   * @param {string} op
   * @param {HTMLElement} [control]
   */
  may(op, control) {
    const app = this.app;
    if (!app.editable) return false; // connecting, reconnecting, resyncing or closed
    if (app.replay && control?.classList.contains("edit")) return false;
    return app.permissions.mayApply(app.role, op);
  }

  update() {
    const app = this.app;
    if (!app.scene) return;
    for (const panel of this.panels) panel.update?.();
    $("session").textContent = app.replay?.name || (app.conn.welcome?.session ?? "");
    $("me").textContent = app.me ? `${this.nameOf(app.me)} (${app.role})` : "";
    enableControls((op, control) => this.may(op, control));
    if (app.viewer.selected && (app.replay || !this.may("node.transform"))) app.viewer.select(null);
  }

  frame() {
    for (const panel of this.panels) panel.frame?.();
  }

  /**
   * A participant's name: the live session's, else the recording's, else the id.
   * @param {string} by
   */
  nameOf(by) {
    const app = this.app;
    return app.scene?.participants.get(by)?.name || app.shown?.participants.get(by)?.name || by;
  }
}
