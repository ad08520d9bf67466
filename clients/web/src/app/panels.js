// The side panel: one section per module under panels/, each mounted once with the app. To add
// a section, write panels/NAME.js (a PanelFactory), give it a <section> in index.html and list
// it in PANELS below. A section redraws in `update` (after the scene or the people changed, at
// most once per frame) and, if it follows the timeline, in `frame` (with every matrix update:
// each rendered frame while playback runs). Controls that change content carry the class
// "edit", those that drive playback or stage the view "stage"; they are enabled by role here.

import { chatPanel } from "./panels/chat.js";
import { marksPanel } from "./panels/marks.js";
import { modelsPanel } from "./panels/models.js";
import { peoplePanel } from "./panels/people.js";
import { playbackPanel } from "./panels/playback.js";
import { volumesPanel } from "./panels/volumes.js";
import { mayEdit, mayStage } from "./permissions.js";
import { $, enableControls } from "./ui.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {object} Panel
 * @property {() => void} [update]  redraw from the scene, the people and the role
 * @property {() => void} [frame]  follow the timeline (called with every matrix update)
 * @typedef {(app: App) => Panel} PanelFactory  finds its section's elements, wires its controls
 */

/** @type {PanelFactory[]} in the order of index.html */
const PANELS = [modelsPanel, volumesPanel, playbackPanel, marksPanel, peoplePanel, chatPanel];

export class Panels {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    this.panels = PANELS.map((make) => make(app));
  }

  /** Whether this page may edit the shown scene (a replayed scene is never edited: the live
   * session has no nodes to edit). */
  get editable() {
    return mayEdit(this.app.role) && !this.app.replay;
  }

  update() {
    const app = this.app;
    if (!app.scene) return;
    for (const panel of this.panels) panel.update?.();
    $("session").textContent = app.replay?.name || (app.conn.welcome?.session ?? "");
    $("me").textContent = app.me ? `${this.nameOf(app.me)} (${app.role})` : "";
    const edit = this.editable;
    enableControls(edit, mayStage(app.role));
    if (!edit && app.viewer.selected) app.viewer.select(null);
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
