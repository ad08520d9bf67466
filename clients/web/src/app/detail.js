// The level of detail: the tessellation number n of every shown node, chosen automatically
// from the speed this machine measures (until the user sets n), and the Detail section that
// shows and sets it (docs/web-client.md, "How a model is shown", step 4).

import { $ } from "./ui.js";

/** @typedef {import("./conference.js").App} App */

/** Warm re-tessellation of every shown node (a lattice edit) the automatic detail allows. */
const AUTO_DETAIL_MS = 10;
const AUTO_RECHECK_MS = 3000;

export class Detail {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** The automatic level of detail's last choice and the figures it came from. */
    /** @type {ReturnType<import("./viewer.js").Viewer["affordableDetail"]> | null} */
    this.choice = null;
    this.pending = false;
    /** @type {number | undefined} timer of the automatic level of detail's second look */
    this.recheck = undefined;
    $("lod").oninput = () => this.app.api.setTessellation(Number($("lod").value));
    $("lod-auto").onchange = () => this.app.api.setAutoDetail($("lod-auto").checked);
  }

  /**
   * Set n by hand: the automatic level of detail turns off.
   * @param {number} n
   */
  set(n) {
    this.app.state.auto = false;
    $("lod-auto").checked = false;
    this.apply(n);
  }

  /**
   * Automatic level of detail on or off; on, it chooses now (within 50 ms) and whenever
   * models come or go.
   * @param {boolean} on
   */
  setAuto(on) {
    this.app.state.auto = on;
    $("lod-auto").checked = on;
    if (on) this.choice = null;
    this.request();
  }

  /**
   * Choose the level of detail once the models being loaded now are in (auto mode only), and
   * look again a few seconds later: the first passes after a load run partly unoptimised, so
   * the second look may only raise n.
   */
  request() {
    window.clearTimeout(this.recheck);
    if (!this.app.state.auto || this.pending) return;
    this.pending = true;
    window.setTimeout(() => {
      this.pending = false;
      this.choose(false);
      this.recheck = window.setTimeout(() => this.choose(true), AUTO_RECHECK_MS);
    }, 50);
  }

  /** @param {boolean} raiseOnly */
  choose(raiseOnly) {
    const viewer = this.app.viewer;
    if (!this.app.state.auto || viewer.nodes.size === 0) return;
    const choice = viewer.affordableDetail(AUTO_DETAIL_MS);
    if (raiseOnly && choice.n <= viewer.n) return;
    this.choice = choice;
    if (choice.n !== viewer.n) this.apply(choice.n);
  }

  /** @param {number} n */
  apply(n) {
    this.app.state.n = n;
    $("lod").value = String(n);
    $("lod-value").textContent = String(n);
    this.app.viewer.setTessellation(n);
    this.app.overlays.update();
    this.showTriangles();
  }

  showTriangles() {
    $("tris").textContent = `${this.app.viewer.triangleCount().toLocaleString("en")} triangles`;
  }
}
