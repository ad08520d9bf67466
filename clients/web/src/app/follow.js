// Following the presenter's camera. Those whose role leads the view (it may send `follow`: the
// welcome's permissions) stream their camera and say so with `follow {on: true}`; everyone else
// follows by default, and may stop (the box in People, or by turning the view themselves). A
// page follows one leader: the one who most recently asked to be followed and is still online
// and leading, else the leader whose camera moved last. The server keeps each participant's
// newest camera, follow and following frame and sends them to a page that joins, so a late
// joiner (or a reload) shows the presenter's view at once. Whether a page follows is itself
// sent (`following`), for the people list.

import { toast } from "./ui.js";

/** @typedef {import("./conference.js").App} App */

export class Follow {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, number>} leader -> when (page clock, ms) they last asked to be followed */
    this.asks = new Map();
    /** @type {Map<string, {frame: any, at: number}>} leader -> their newest camera frame */
    this.cameras = new Map();
    /** @type {Map<string, boolean>} participant -> whether their page follows */
    this.following = new Map();
    /** @type {boolean | null} the choice made on this page (null: the role's default) */
    this.choice = null;
    /** Whether this page led at the last update (to announce a change of role). */
    this.led = false;
    this.applying = false;
    /** @type {string | null} the leader whose camera was applied last */
    this.applied = null;
  }

  /** Whether this page's participant leads the view. */
  get leads() {
    return this.app.permissions.leads(this.app.role);
  }

  /** Whether this page follows: its own choice, else on unless it leads. Leaders never do. */
  get on() {
    if (this.leads) return false;
    return this.choice ?? true;
  }

  /** The participant this page follows now, or null. */
  leader() {
    const scene = this.app.scene;
    if (!scene) return null;
    const leading = (/** @type {string} */ pid) => {
      const person = scene.participants.get(pid);
      return pid !== this.app.me && !!person?.online && this.app.permissions.leads(person.role);
    };
    const latest = (/** @type {Map<string, number>} */ map) => {
      let best = null;
      let when = -Infinity;
      for (const [pid, at] of map) if (leading(pid) && at > when) [best, when] = [pid, at];
      return best;
    };
    return latest(this.asks) ?? latest(new Map([...this.cameras].map(([pid, c]) => [pid, c.at])));
  }

  /** @param {any} f a camera, follow or following frame */
  receive(f) {
    if (f.kind === "following") {
      this.following.set(f.by, f.on);
      this.app.requestRefresh();
      return;
    }
    if (f.kind === "follow") {
      if (f.on) this.asks.set(f.by, performance.now());
      else this.asks.delete(f.by);
    } else this.cameras.set(f.by, { frame: f, at: performance.now() });
    this.apply();
    this.app.requestRefresh();
  }

  /** Take the followed leader's newest camera, when following. */
  apply() {
    const leader = this.leader();
    const camera = leader === null ? undefined : this.cameras.get(leader);
    if (!this.on || !camera) return;
    const f = camera.frame;
    const viewer = this.app.viewer;
    const cam = viewer.camera;
    this.applying = true;
    cam.position.fromArray(f.eye);
    cam.up.fromArray(f.up);
    cam.fov = f.fov;
    cam.updateProjectionMatrix();
    viewer.orbit.target.fromArray(f.target);
    viewer.orbit.update();
    this.applying = false;
    this.applied = leader;
    viewer.framed = true; // the presenter's view, not one framed here
    viewer.render();
  }

  /**
   * Follow or not, by this page's choice (kept for the tab's reloads) and told to the others.
   * @param {boolean} on
   */
  set(on) {
    this.choice = on;
    try {
      sessionStorage.setItem(this.slot(), on ? "1" : "0");
    } catch {
      // not remembered
    }
    this.announce();
    if (on) this.apply();
    this.app.requestRefresh();
  }

  slot() {
    return `lattice.follow.${this.app.token.slice(-16)}`;
  }

  /** After a welcome: the remembered choice, the following frame, and a leader's follow. */
  joined() {
    try {
      const kept = sessionStorage.getItem(this.slot());
      if (kept !== null) this.choice = kept === "1";
    } catch {
      // nothing remembered
    }
    this.led = false;
    this.update();
    this.announce();
  }

  /** Tell the others whether this page follows. */
  announce() {
    this.app.conn.ephemeral({ kind: "following", on: this.on });
  }

  /** The role may have changed: a page that starts leading asks to be followed (and sends its
   * camera), one that stops leading withdraws. */
  update() {
    const leads = this.leads;
    if (leads === this.led) return;
    this.led = leads;
    this.app.conn.ephemeral({ kind: "follow", on: leads });
    // The camera goes along once it shows something (the first framing sends it otherwise).
    if (leads && this.app.viewer.framed) this.app.eph.sendCamera();
    else this.apply();
    this.announce();
  }

  /** The user turned the view by hand: a page that followed stops (and says so). */
  userMoved() {
    if (!this.on || this.applying) return;
    this.set(false);
    toast("You stopped following the presenter's view (People: follow).");
  }
}
