// The conference view's hub: the connection and its scene mirror, the 3D view, and the parts
// that show them, each in a module of its own (docs/web-client.md):
//
//   surfaces.js   models fetched, rounded and tessellated into the view
//   detail.js     the level of detail (automatic or set by hand) and its controls
//   overlays.js   pins, pointers and incision lines on the surfaces
//   ephemeral.js  the ephemeral lane: pointers, drags, the presenter's camera
//   follow.js     following the presenter's camera
//   slices.js     the volumes' slice planes, textured quads at their world position
//   trails.js     motion trails: each trail's path over the timeline, and where it is now
//   replay.js     a replay session's recording, shown at the shared transport's position
//   panels.js     the side panel's sections (panels/*.js)
//   input.js      the canvas: clicks that pin, draw or measure, the pointer others see
//   picking.js    what a click may land on (visible, opaque enough, not locked)
//   history.js    undo and redo of this page's edits
//   states.js     the connection as the user sees it; links that cannot join
//   identity.js   who the page joins as (the guest's name and key)
//   api.js        window.latticeApp
//
// The parts reach each other through this object; none of them opens a connection of its own.

import { makeApi } from "./api.js";
import { Connection } from "./connection.js";
import { Detail } from "./detail.js";
import { flyTo } from "./camera.js";
import { Ephemeral } from "./ephemeral.js";
import { userMessage } from "./errors.js";
import { Follow } from "./follow.js";
import { History } from "./history.js";
import { askName, joinFields } from "./identity.js";
import { wireCanvas } from "./input.js";
import { anchorWorld } from "./measure.js";
import { Overlays } from "./overlays.js";
import { linkToken, socketUrl } from "./link.js";
import { Panels } from "./panels.js";
import "./optypes/index.js"; // registers the scene parts and their op types
import { Permissions } from "./permissions.js";
import { CLICK_THROUGH } from "./picking.js";
import { FIRST_N } from "./prepare.js";
import { takePreparer } from "./preparer.js";
import { nodeMatrix, playbackPosition, sceneHash, segmentAt, trackDuration } from "./scene.js";
import { SlicePlanes } from "./slices.js";
import { Surfaces } from "./surfaces.js";
import { LinkState } from "./states.js";
import { Trails } from "./trails.js";
import { $, throttle, toast } from "./ui.js";
import { Viewer, matrixFromRows, setOpacity } from "./viewer.js";

/**
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {import("./replay.js").Replay} Replay
 * @typedef {{node: string, patch: number, u: number, v: number}} Anchor  a point picked on a surface
 */

/** Seconds between the page's checks of its mirror against the server's scene hash. */
const VERIFY_EVERY_MS = 20_000;

export class App {
  /** @type {Permissions} */
  #permissions = new Permissions();
  /** @type {object | null} the welcome #permissions come from */
  #permissionsOf = null;

  constructor() {
    this.token = linkToken();
    /** One object for every adjustable setting. */
    this.state = {
      n: FIRST_N,
      auto: true,
      tool: "orbit",
      gizmo: /** @type {string | null} */ (null),
      /** Models fainter than this let clicks through (picking.js). */
      clickThrough: CLICK_THROUGH,
    };
    this.status = "connecting";
    /** Set by leave(): the page closed its connection itself. */
    this.leaving = false;
    /** @type {string | null} the selected mark (annotation or incision id) */
    this.selection = null;
    /** @type {string | null} node the gizmo edits */
    this.selected = null;
    /** @type {Anchor[]} points of the incision being drawn */
    this.draft = [];
    /** @type {Replay | null} set when the session's meta names a recording */
    this.replay = null;
    /** @type {Promise<void> | null} */
    this.sessionInfo = null;
    this.preparer = takePreparer();
    this.surfaces = new Surfaces(this);
    this.detail = new Detail(this);
    this.overlays = new Overlays(this);
    this.eph = new Ephemeral(this);
    this.follow = new Follow(this);
    this.history = new History(this);
    this.link = new LinkState(this);
    // A link without a name lets the guest name themselves (asked before joining); a reusable
    // one makes each tab a participant of its own (identity.js).
    const fields = joinFields(this.token);
    /** @type {number | null} performance.now() of the first frame that drew every model */
    this.completeAt = null;
    this.conn = new Connection(socketUrl(), this.token, {
      scene: (scene, changed) => this.onScene(scene, changed),
      eph: (frame) => this.eph.receive(frame),
      status: (status, detail) => this.onStatus(status, detail),
      error: (code, message) => this.link.error(code, message),
    }, { hello: fields ?? {}, start: fields !== null && this.token !== "" });
    if (!this.token) queueMicrotask(() => this.link.end("no_link"));
    else if (fields === null) {
      askName(this.token).then(() => {
        this.conn.hello = joinFields(this.token) ?? {};
        this.conn.open();
      });
    }
    // After the socket, so that its handshake (a round trip or two to a remote server, and the
    // welcome the server then sends) overlaps the WebGL set-up (100-200 ms under software GL).
    // No socket event reaches the page before this constructor returns.
    this.viewer = new Viewer($("view"));
    this.slices = new SlicePlanes(this);
    this.trails = new Trails(this);
    /** Server time (s) of the last frame's matrices. */
    this.frameTime = 0;
    /** Overlays and panels are due at the next frame (set by requestRefresh). */
    this.stale = false;
    this.viewer.onFrame = () => {
      if (this.stale) {
        this.stale = false;
        this.trails.update();
        this.overlays.update();
        this.panels.update();
      }
      this.updateMatrices();
      this.overlays.frame();
    };
    this.viewer.onRendered = () => this.rendered();
    this.viewer.onCamera = throttle(100, () => this.eph.sendCamera());
    // The user turning the view by hand stops following (follow.js).
    this.viewer.orbit.addEventListener("start", () => this.follow.userMoved());
    this.viewer.onDrag = () => this.eph.gizmo(false);
    this.viewer.onDragEnd = () => this.eph.gizmo(true);
    this.api = makeApi(this);
    // Divergence check: compare the mirror's hash with the server's now and then.
    window.setInterval(() => this.verify().catch(() => {}), VERIFY_EVERY_MS);
    this.panels = new Panels(this);
    wireCanvas(this);
    this.viewer.setTessellation(this.state.n);
    this.detail.showTriangles();
  }

  get scene() {
    return this.conn.scene;
  }

  /** The scene whose nodes are shown: the recording's at the replay position in a replay
   * session (participants and chat stay those of the live scene), else the live one. */
  get shown() {
    return this.replay ? (this.replay.player?.scene ?? null) : this.conn.scene;
  }

  /** This page's role now: the scene's (a grant or revoke applies at once), else the welcome's. */
  get role() {
    const me = this.me;
    return (me && this.conn.scene?.participants.get(me)?.role) ?? this.conn.welcome?.role ?? null;
  }

  get me() {
    return this.conn.welcome?.participant ?? null;
  }

  /** What each role may do: the latest welcome's table (nothing before the first). */
  get permissions() {
    const welcome = this.conn.welcome;
    if (welcome && welcome !== this.#permissionsOf) {
      this.#permissions = new Permissions(welcome.permissions);
      this.#permissionsOf = welcome;
    }
    return this.#permissions;
  }

  /** Whether edits can be sent now: live, synced with the server, and the link still valid. */
  get editable() {
    return this.status === "live" && this.conn.synced && this.link.fatal === null;
  }

  /**
   * Select a mark (annotation or incision id; null clears) and, with `fly`, fly the camera to
   * it. Resolves when the camera has arrived.
   * @param {string | null} id
   * @param {boolean} [fly]
   */
  async selectMark(id, fly = false) {
    this.selection = id;
    this.requestRefresh();
    if (!fly || id === null) return;
    const scene = this.shown;
    const annotation = scene?.annotations.get(id);
    const incision = scene?.incisions.get(id);
    /** @type {[string, number, number, number][]} */
    const anchors = annotation
      ? [annotation.anchor, ...annotation.anchors]
      : incision ? incision.points.map((p) => [incision.node, p[0], p[1], p[2]]) : [];
    const points = anchors.map((a) => anchorWorld(this, a)).filter((p) => p !== null);
    if (!points.length) return;
    const centre = points.reduce((sum, p) => sum.add(p), points[0].clone().multiplyScalar(0)).multiplyScalar(1 / points.length);
    const spread = Math.max(...points.map((p) => p.distanceTo(centre)));
    const view = this.viewer.nodes.get(anchors[0][0]);
    // Close enough to see the mark and what is around it: a third of the model, or the mark.
    const distance = Math.max(3 * spread, 0.35 * (view?.diagonal ?? 100));
    this.follow.userMoved();
    await flyTo(this, centre, distance);
  }

  /** Whether every node of the shown scene has its geometry in the view. */
  get complete() {
    const scene = this.shown;
    return scene !== null && this.surfaces.building === 0 && this.viewer.nodes.size === scene.nodes.size;
  }

  /** A frame was drawn: the first one that shows every model is the page's first complete
   * frame, and the time to load what only later needs is after it. */
  rendered() {
    if (this.completeAt !== null || !this.complete || this.viewer.nodes.size === 0) return;
    this.completeAt = performance.now();
    this.viewer.loadGizmo(); // the gizmo's code, for the first drag
  }

  /** `Authorization` header of the page's HTTP requests. */
  get auth() {
    return { headers: { Authorization: `Bearer ${this.token}` } };
  }

  /**
   * Submit an op; failures are shown to the user and passed on to the caller.
   * @param {any} op
   */
  submit(op) {
    return this.conn.submit(op).catch((err) => {
      toast(userMessage(err));
      throw err;
    });
  }

  // -- scene mirror -> view --------------------------------------------------------------------
  /**
   * @param {Scene} scene
   * @param {any[] | null} changed
   */
  onScene(scene, changed) {
    for (const record of changed ?? []) this.eph.committed(record);
    if (this.selection && !scene.annotations.has(this.selection) && !scene.incisions.has(this.selection)) this.selection = null;
    this.follow.update();
    this.link.badge(); // synced now, perhaps
    if (!this.replay) this.surfaces.show(scene);
    this.slices.update();
    this.refreshAll();
  }

  /** Refresh overlays and panels once at the next frame: surfaces built or moved one after the
   * other (a replay jump rebuilds several) cost one refresh, not one each. */
  requestRefresh() {
    this.stale = true;
    this.viewer?.render(); // (none yet while the constructor opens the connection)
  }

  refreshAll() {
    this.trails.update();
    this.updateMatrices();
    this.overlays.update();
    this.panels.update();
    this.viewer.render();
  }

  /** Node world matrices: scene transform, tracks at the playback position, drags. */
  updateMatrices() {
    const live = this.scene;
    if (!live) return;
    this.replay?.sync();
    const replay = this.replay;
    const scene = this.shown ?? live;
    // A replay's recorded tracks animate at the recorded server time (format section 13.3).
    const t = replay?.player ? replay.player.recording.t0 + replay.position : this.conn.serverTime();
    const override = this.eph.overrides();
    this.frameTime = t;
    this.trails.frame(scene, t, override);
    for (const [id, view] of this.viewer.nodes) {
      const node = scene.nodes.get(id);
      if (!node) continue;
      matrixFromRows(nodeMatrix(scene, id, t, override), view.group.matrix);
      view.group.matrixWorldNeedsUpdate = true;
      view.group.visible = node.visible;
      const material = /** @type {import("three").MeshStandardMaterial} */ (view.mesh.material);
      material.color.setRGB(node.color[0], node.color[1], node.color[2]);
      setOpacity(material, node.opacity);
    }
    const now = this.conn.serverTime();
    const transport = live.playback;
    const playing = segmentAt(transport, now)[0] || transport.current[0];
    // Frames while the timeline moves, and until a scheduled change takes effect: a seek or a
    // pause stamped a little ahead of this page's clock would otherwise leave the last pose
    // before it on screen.
    const moving = replay ? playing : playing && scene.tracks.size > 0;
    this.viewer.animate = moving || now < transport.current[3];
    this.panels.frame();
  }

  /** The timeline shown: position and duration (s), a replay's or the scene's tracks'. */
  timeline() {
    const replay = this.replay;
    const scene = /** @type {Scene} */ (this.shown ?? this.scene);
    if (replay) return { position: replay.position, duration: replay.duration };
    return { position: playbackPosition(scene, this.conn.serverTime()), duration: trackDuration(scene) };
  }

  // -- the session -----------------------------------------------------------------------------
  /** Read the session's meta once; in a replay session download and read the recording. */
  loadSession() {
    const session = this.conn.welcome?.session;
    if (this.sessionInfo || !session) return;
    this.sessionInfo = (async () => {
      const r = await fetch(`/api/sessions/${encodeURIComponent(session)}`, this.auth);
      if (!r.ok) throw new Error(`session info: HTTP ${r.status}`);
      const meta = (await r.json()).meta ?? {};
      if (typeof meta.replay !== "string") return;
      // The recording's reader is only for replay sessions: a chunk of its own.
      const { Replay } = await import("./replay.js");
      const replay = new Replay(this, meta);
      this.replay = replay;
      this.refreshAll();
      await replay.load();
    })();
    this.sessionInfo.catch((err) => {
      this.sessionInfo = null; // tried again on the next welcome
      toast(userMessage(err));
    });
  }

  /**
   * Compare the mirror's scene hash with the server's (GET /api/sessions/{id}) when both are at
   * the same seq; on a mismatch ask for a fresh snapshot. Resolves true (equal), false
   * (different: resync requested) or null (not comparable now: the seqs differ).
   */
  async verify() {
    const session = this.conn.welcome?.session;
    if (!session || !this.scene) return null;
    const r = await fetch(`/api/sessions/${encodeURIComponent(session)}`, this.auth);
    if (!r.ok) throw new Error(`session check: HTTP ${r.status}`);
    const body = await r.json();
    if (body.seq !== this.conn.seq || !this.scene) return null;
    const equal = body.hash === sceneHash(this.scene);
    if (!equal) this.conn.send({ t: "resync" });
    return equal;
  }

  /**
   * @param {string} status
   * @param {string} detail
   */
  onStatus(status, detail) {
    this.link.status(status, detail);
    if (status === "live") {
      this.follow.joined();
      this.loadSession();
    }
  }
}
