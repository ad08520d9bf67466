// The conference view: joins the session named by the link's token, mirrors the scene, rounds
// and tessellates every model locally, and exposes `window.latticeApp` (docs/web-client.md).

import { Vector3 } from "three";

import { decodeLattice } from "../lattice/decode.js";
import { createLatticeMesh } from "../lattice/mesh.js";
import { buildStencil } from "../lattice/rounding.js";
import { LatticeSurface } from "../lattice/tessellate.js";
import { Connection } from "./connection.js";
import { userMessage } from "./errors.js";
import { Player, readRecording, transportPosition } from "./recording.js";
import {
  matmul,
  nodeMatrix,
  playbackPosition,
  sceneHash,
  segmentAt,
  sortedEntries,
  trackDuration,
  trackPose,
} from "./scene.js";
import { sha256Hex } from "./sha256.js";
import { $, clock, el, enableControls, fill, toast } from "./ui.js";
import { Viewer, matrixFromRows, rowsFromMatrix } from "./viewer.js";

const CONTENT = new Set(["host", "presenter", "editor", "bot"]);
const STAGE = new Set(["host", "presenter", "bot"]);
const PIN = 0xffcc00;
const IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
const POINTER_COLORS = [0x4cc9f0, 0xf72585, 0x80ed99, 0xffa62b, 0xb388eb];
/** Warm re-tessellation of every shown node (a lattice edit) the automatic detail allows. */
const AUTO_DETAIL_MS = 10;
const AUTO_RECHECK_MS = 3000;
const STENCIL_CACHE = 32; // stencils of custom weight sets kept (a few MB at most)

/**
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {{base: ReturnType<typeof createLatticeMesh>, stencil: import("../lattice/rounding.js").RoundingStencil}} Model
 * @typedef {{model: string, weights: string, vertices: string, surface: LatticeSurface | null, build: number}} Entry
 * @typedef {object} Replay  a replay session's recording and where it is shown
 * @property {string} sha256
 * @property {string} name
 * @property {Player | null} player  null until the recording is downloaded and read
 * @property {number} duration  s (meta.duration until the recording is read)
 * @property {number} position  s, the transport's position at the last frame
 * @property {number | null} preview  s, the host's scrubber while dragging (not sent yet)
 * @property {string | null} damage  where a damaged recording stops
 * @property {number | null} changedAt  server time (s) the replayed scene last moved
 */

/**
 * Overrides of a node as a comparable key.
 * @param {Map<number, any>} map
 */
const keyOf = (map) => JSON.stringify([...map].sort((a, b) => a[0] - b[0]));

/**
 * Throttle: run at most every `ms` milliseconds, trailing call kept.
 * @param {number} ms
 * @param {() => void} fn
 */
function throttle(ms, fn) {
  let last = 0;
  let timer = 0;
  return () => {
    const wait = last + ms - Date.now();
    if (wait <= 0) {
      last = Date.now();
      fn();
    } else if (!timer) {
      timer = window.setTimeout(() => {
        timer = 0;
        last = Date.now();
        fn();
      }, wait);
    }
  };
}

class App {
  constructor() {
    const params = new URLSearchParams(location.hash.slice(1));
    this.token = params.get("token") ?? new URLSearchParams(location.search).get("token") ?? "";
    /** One object for every adjustable setting. */
    this.state = { n: 4, auto: true, tool: "orbit", follow: false, gizmo: /** @type {string | null} */ (null) };
    /** The automatic level of detail's last choice and the figures it came from. */
    /** @type {ReturnType<Viewer["affordableDetail"]> | null} */
    this.detail = null;
    this.autoPending = false;
    /** @type {number | undefined} timer of the automatic level of detail's second look */
    this.autoRecheck = undefined;
    /** @type {Map<string, Promise<Model>>} */
    this.models = new Map();
    /** @type {Map<string, Entry>} */
    this.entries = new Map();
    /** @type {Map<string, import("../lattice/rounding.js").RoundingStencil>} model|weights -> stencil */
    this.stencils = new Map();
    /** @type {Map<string, [string, number, number, number]>} */
    this.pointers = new Map();
    /** @type {Map<string, number[]>} key "by|node" */
    this.drags = new Map();
    /** @type {{node: string, transform: number[]} | null} */
    this.localDrag = null;
    /** @type {{node: string, patch: number, u: number, v: number}[]} */
    this.draft = [];
    /** @type {Map<string, {key: string, points: {patch: number, u: number, v: number}[]}>} */
    this.incisionPaths = new Map();
    this.status = "connecting";
    /** @type {Replay | null} set when the session's meta names a recording */
    this.replay = null;
    /** @type {Promise<void> | null} */
    this.sessionInfo = null;
    this.applyingCamera = false;
    this.builds = 0;
    /** @type {string | null} node the gizmo edits */
    this.selected = null;
    /** @type {{x: number, y: number} | null} last pointer position on the canvas */
    this.last = null;
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    this.conn = new Connection(`${scheme}//${location.host}/ws`, this.token, {
      scene: (scene, changed) => this.onScene(scene, changed),
      eph: (frame) => this.onEph(frame),
      status: (status, detail) => this.onStatus(status, detail),
      error: (code, message) => toast(userMessage({ code, message })),
    });
    // After the socket, so that its handshake (a round trip or two to a remote server, and the
    // welcome the server then sends) overlaps the WebGL set-up (100-200 ms under software GL).
    // No socket event reaches the page before this constructor returns.
    this.viewer = new Viewer($("view"));
    /** Overlays and panels are due at the next frame (set by requestRefresh). */
    this.stale = false;
    this.viewer.onFrame = () => {
      if (this.stale) {
        this.stale = false;
        this.updateOverlays();
        this.updatePanels();
      }
      this.updateMatrices();
    };
    this.viewer.onCamera = throttle(100, () => this.sendCamera());
    this.viewer.onDrag = () => this.onGizmo(false);
    this.viewer.onDragEnd = () => this.onGizmo(true);
    this.api = this.makeApi();
    // Divergence check: compare the mirror's hash with the server's now and then.
    window.setInterval(() => this.verify().catch(() => {}), 20_000);
    this.wire();
    this.viewer.setTessellation(this.state.n);
    this.showTriangles();
  }

  get scene() {
    return this.conn.scene;
  }

  /** The scene whose nodes are shown: the recording's at the replay position in a replay
   * session (participants and chat stay those of the live scene), else the live one. */
  get shown() {
    return this.replay ? (this.replay.player?.scene ?? null) : this.conn.scene;
  }

  get role() {
    return this.conn.welcome?.role ?? null;
  }

  get me() {
    return this.conn.welcome?.participant ?? null;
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
    for (const record of changed ?? []) {
      if (record.type === "node.transform") {
        this.drags.delete(`${record.by}|${record.node}`);
        if (record.by === this.me && this.localDrag?.node === record.node) this.localDrag = null;
      }
    }
    if (!this.replay) this.showNodes(scene);
    this.refreshAll();
  }

  /**
   * Views for the nodes of a scene: new ones built, removed ones dropped, changed ones updated.
   * @param {Scene} scene
   */
  showNodes(scene) {
    for (const id of this.entries.keys()) {
      if (!scene.nodes.has(id)) {
        this.entries.delete(id);
        this.viewer.removeNode(id);
        this.requestAutoDetail();
      }
    }
    for (const id of scene.nodes.keys()) this.ensureView(id);
  }

  // -- replay sessions (docs/protocol.md section 13) -----------------------------------------
  /** Read the session's meta once; in a replay session download and read the recording. */
  loadSession() {
    const session = this.conn.welcome?.session;
    if (this.sessionInfo || !session) return;
    const auth = { headers: { Authorization: `Bearer ${this.token}` } };
    this.sessionInfo = (async () => {
      const r = await fetch(`/api/sessions/${encodeURIComponent(session)}`, auth);
      if (!r.ok) throw new Error(`session info: HTTP ${r.status}`);
      const meta = (await r.json()).meta ?? {};
      if (typeof meta.replay !== "string") return;
      /** @type {Replay} */
      const replay = {
        sha256: meta.replay,
        name: String(meta.name ?? ""),
        player: null,
        duration: Number(meta.duration) || 0,
        position: 0,
        preview: null,
        damage: null,
        changedAt: null,
      };
      this.replay = replay;
      this.refreshAll();
      const got = await fetch(`/api/replays/${replay.sha256}`, auth);
      if (!got.ok) throw new Error(`recording ${replay.sha256.slice(0, 8)}: HTTP ${got.status}`);
      const data = new Uint8Array(await got.arrayBuffer());
      if (sha256Hex(data) !== replay.sha256) throw new Error(`recording ${replay.sha256.slice(0, 8)}: the download does not match its sha256`);
      const recording = readRecording(data);
      replay.damage = recording.damage?.message ?? null;
      if (replay.damage) toast(replay.damage);
      replay.player = await Player.open(recording);
      replay.duration = replay.player.duration;
      this.syncReplay(true);
    })();
    this.sessionInfo.catch((err) => {
      this.sessionInfo = null; // tried again on the next welcome
      toast(userMessage(err));
    });
  }

  /**
   * Bring the replayed scene to the transport's position (or the host's scrubber preview) now;
   * when it moved, show its nodes, marks and panels.
   * @param {boolean} [force] show the scene even when it did not move
   */
  syncReplay(force = false) {
    const replay = this.replay;
    const player = replay?.player;
    const live = this.conn.scene;
    if (!replay || !player || !live) return;
    replay.position = replay.preview ?? transportPosition(live.playback, this.conn.serverTime(), replay.duration);
    const target = player.targetIndex(replay.position);
    if (target === player.index && !force) return;
    player
      .moveTo(target)
      .then((changed) => {
        if (!changed && !force) return;
        replay.changedAt = this.conn.serverTime();
        this.showNodes(player.scene);
        this.requestRefresh();
      })
      .catch((err) => toast(userMessage(err)));
  }

  /** Refresh overlays and panels once at the next frame: surfaces built or moved one after the
   * other (a replay jump rebuilds several) cost one refresh, not one each. */
  requestRefresh() {
    this.stale = true;
    this.viewer.render();
  }

  refreshAll() {
    this.updateMatrices();
    this.updateOverlays();
    this.updatePanels();
    this.viewer.render();
  }

  /**
   * Compare the mirror's scene hash with the server's (GET /api/sessions/{id}) when both are at
   * the same seq; on a mismatch ask for a fresh snapshot. Resolves true (equal), false
   * (different: resync requested) or null (not comparable now: the seqs differ).
   */
  async verify() {
    const session = this.conn.welcome?.session;
    if (!session || !this.scene) return null;
    const r = await fetch(`/api/sessions/${encodeURIComponent(session)}`, {
      headers: { Authorization: `Bearer ${this.token}` },
    });
    if (!r.ok) throw new Error(`session check: HTTP ${r.status}`);
    const body = await r.json();
    if (body.seq !== this.conn.seq || !this.scene) return null;
    const equal = body.hash === sceneHash(this.scene);
    if (!equal) this.conn.send({ t: "resync" });
    return equal;
  }

  /** @param {string} sha */
  loadModel(sha) {
    let model = this.models.get(sha);
    if (!model) {
      const embedded = this.replay?.player?.recording.models.get(sha);
      model = (embedded ? Promise.resolve(embedded) : fetch(`/api/models/${sha}`, { headers: { Authorization: `Bearer ${this.token}` } })
        .then((r) => {
          if (!r.ok) throw new Error(`model ${sha.slice(0, 8)}: HTTP ${r.status}`);
          return r.arrayBuffer();
        }))
        .then((buffer) => {
          const base = createLatticeMesh(decodeLattice(new Uint8Array(buffer)));
          return { base, stencil: buildStencil(base) };
        });
      model.catch(() => this.models.delete(sha)); // retry on the next scene change
      this.models.set(sha, model);
    }
    return model;
  }

  /**
   * Create, rebuild (weights changed) or warm-update (vertices moved) a node's surface.
   * @param {string} id
   */
  ensureView(id) {
    const node = /** @type {import("./scene.js").SceneNode} */ (this.shown?.nodes.get(id));
    const weights = keyOf(node.vertexWeights) + keyOf(node.edgeWeights);
    const vertices = keyOf(node.vertices);
    const entry = this.entries.get(id);
    if (entry && entry.model === node.model && entry.weights === weights) {
      if (entry.vertices !== vertices && entry.surface) {
        entry.vertices = vertices;
        this.loadModel(node.model).then((model) => {
          entry.surface?.setVertices(this.positions(model, node));
          const view = this.viewer.nodes.get(id);
          if (view) this.viewer.refresh(view);
          this.requestRefresh();
        });
      }
      return;
    }
    const build = ++this.builds;
    /** @type {Entry} */
    const fresh = { model: node.model, weights, vertices, surface: null, build };
    this.entries.set(id, fresh);
    this.loadModel(node.model)
      // One build per task: the page stays responsive, and a build superseded meanwhile (a
      // replay scrubbed on) is skipped before it starts.
      .then((model) => new Promise((resolve) => window.setTimeout(() => resolve(model), 0)))
      .then((/** @type {Model} */ model) => {
        if (this.entries.get(id)?.build !== build) return; // superseded meanwhile
        const current = this.shown?.nodes.get(id);
        if (!current) return; // gone meanwhile (a replay moved on)
        const custom = current.vertexWeights.size > 0 || current.edgeWeights.size > 0;
        const mesh = createLatticeMesh({
          vertices: this.positions(model, current),
          offsets: model.base.topology.offsets,
          indices: model.base.topology.indices,
          topology: model.base.topology,
          vertexWeights: withOverrides(model.base.vertexWeights, current.vertexWeights),
          edgeWeights: withOverrides(model.base.edgeWeights, current.edgeWeights),
        });
        fresh.surface = new LatticeSurface(mesh, custom ? this.stencil(node.model, weights, mesh) : model.stencil);
        fresh.vertices = keyOf(current.vertices);
        this.viewer.addNode(id, fresh.surface);
        if (!this.viewer.framed && !this.state.follow) {
          this.updateMatrices();
          this.viewer.frameAll();
        }
        this.requestRefresh();
        this.showTriangles();
        this.requestAutoDetail();
      })
      .catch((err) => toast(`${userMessage("model")} ${err.message ?? err}`));
  }

  /**
   * The rounding stencil of a model with custom weights, kept for the last few weight sets
   * (a replay scrubbed back and forth meets the same ones again).
   * @param {string} sha
   * @param {string} weights key of the node's weight overrides
   * @param {ReturnType<typeof createLatticeMesh>} mesh
   */
  stencil(sha, weights, mesh) {
    const key = `${sha}|${weights}`;
    let stencil = this.stencils.get(key);
    if (stencil) this.stencils.delete(key);
    else stencil = buildStencil(mesh);
    this.stencils.set(key, stencil);
    if (this.stencils.size > STENCIL_CACHE) this.stencils.delete(/** @type {string} */ (this.stencils.keys().next().value));
    return stencil;
  }

  /**
   * The model's control vertices with the node's lattice edits.
   * @param {Model} model
   * @param {import("./scene.js").SceneNode} node
   */
  positions(model, node) {
    const X = model.base.vertices.slice();
    for (const [i, p] of node.vertices) X.set(p, 3 * i);
    return X;
  }

  /** Node world matrices: scene transform, tracks at the playback position, drags. */
  updateMatrices() {
    const live = this.scene;
    if (!live) return;
    this.syncReplay();
    const replay = this.replay;
    const scene = this.shown ?? live;
    // A replay's recorded tracks animate at the recorded server time (format section 13.3).
    const t = replay?.player ? replay.player.recording.t0 + replay.position : this.conn.serverTime();
    /** @type {Map<string, number[]>} */
    const override = new Map();
    for (const [key, m] of this.drags) override.set(key.slice(key.indexOf("|") + 1), m);
    if (this.localDrag) override.set(this.localDrag.node, this.localDrag.transform);
    for (const [id, view] of this.viewer.nodes) {
      const node = scene.nodes.get(id);
      if (!node) continue;
      matrixFromRows(nodeMatrix(scene, id, t, override), view.group.matrix);
      view.group.matrixWorldNeedsUpdate = true;
      view.group.visible = node.visible;
      const material = /** @type {import("three").MeshStandardMaterial} */ (view.mesh.material);
      material.color.setRGB(node.color[0], node.color[1], node.color[2]);
      material.opacity = node.opacity;
      material.transparent = node.opacity < 1;
      material.depthWrite = node.opacity >= 1;
    }
    const now = this.conn.serverTime();
    const transport = live.playback;
    const playing = segmentAt(transport, now)[0] || transport.current[0];
    // A replay moves while its transport plays, or until a scheduled change takes effect.
    this.viewer.animate = replay ? playing || now < transport.current[3] : playing && scene.tracks.size > 0;
    const duration = replay ? replay.duration : trackDuration(scene);
    const position = replay ? replay.position : playbackPosition(scene, t);
    $("time").textContent = `${clock(position)} / ${clock(duration)}`;
    const seek = $("seek");
    seek.max = String(duration || 1);
    if (document.activeElement !== seek && replay?.preview == null) seek.value = String(position);
    $("play").textContent = transport.current[0] ? "Pause" : "Play";
  }

  /** Pins, pointers and incision lines of every shown node, on the current tessellation. */
  updateOverlays() {
    const scene = this.shown;
    if (!scene || !this.scene) return;
    const colors = [...this.scene.participants.keys()].sort();
    for (const [id, view] of this.viewer.nodes) {
      const pins = [];
      for (const ann of scene.annotations.values()) {
        if (ann.anchor[0] === id) pins.push({ at: anchorPoint(ann.anchor), color: PIN });
      }
      for (const [by, anchor] of this.pointers) {
        if (anchor[0] !== id) continue;
        const color = POINTER_COLORS[colors.indexOf(by) % POINTER_COLORS.length];
        pins.push({ at: anchorPoint(anchor), color, scale: 0.008 });
      }
      for (const p of this.draft) if (p.node === id) pins.push({ at: p, color: 0xff3b30, scale: 0.006 });
      const lines = [];
      for (const [key, inc] of scene.incisions) {
        if (inc.node === id) lines.push({ points: this.incisionPath(key, view.surface, inc.points), closed: inc.closed });
      }
      this.viewer.setOverlays(view, pins, lines);
    }
  }

  /**
   * Surface points of an incision: its anchors, with 7 points between each pair projected onto
   * the surface (cached per incision and surface state).
   * @param {string} key
   * @param {LatticeSurface} surface
   * @param {[number, number, number][]} anchors
   */
  incisionPath(key, surface, anchors) {
    const stamp = `${anchors.length}:${surface.vertices.length}:${surface.vertices[0]}`;
    const cached = this.incisionPaths.get(key);
    if (cached?.key === stamp) return cached.points;
    const at = surface.evaluate(anchors.map((a) => a[0]), anchors.map((a) => a[1]), anchors.map((a) => a[2])).points;
    const chord = [];
    for (let k = 0; k + 1 < anchors.length; k++) {
      for (let s = 1; s < 8; s++) {
        for (let d = 0; d < 3; d++) chord.push(at[3 * k + d] + ((at[3 * k + 3 + d] - at[3 * k + d]) * s) / 8);
      }
    }
    const found = chord.length ? surface.project(chord) : { patch: [], u: [], v: [] };
    const points = [];
    for (let k = 0; k < anchors.length; k++) {
      points.push({ patch: anchors[k][0], u: anchors[k][1], v: anchors[k][2] });
      if (k + 1 === anchors.length) break;
      for (let s = 0; s < 7; s++) {
        const q = 7 * k + s;
        points.push({ patch: found.patch[q], u: found.u[q], v: found.v[q] });
      }
    }
    this.incisionPaths.set(key, { key: stamp, points });
    return points;
  }

  updatePanels() {
    const live = this.scene;
    if (!live) return;
    const scene = this.shown ?? live;
    const people = live.participants;
    const recorded = scene.participants;
    const nameOf = (/** @type {string} */ by) => people.get(by)?.name || recorded.get(by)?.name || by;
    // A replayed scene is not edited: the live session has no nodes to edit.
    const edit = CONTENT.has(this.role ?? "") && !this.replay;
    fill($("nodes"), [...scene.nodes].map(([id, node]) => {
      const visible = el("input", { type: "checkbox", checked: node.visible, className: "edit", title: "visible" });
      visible.onchange = () => this.api.setVisible(id, visible.checked).catch(() => this.updatePanels());
      const opacity = el("input", { type: "range", min: "0", max: "1", step: "0.05", value: String(node.opacity), className: "edit", title: "opacity" });
      opacity.onchange = () => this.api.setOpacity(id, Number(opacity.value)).catch(() => this.updatePanels());
      const pick = el("input", { type: "radio", name: "selected", checked: this.selected === id, className: "edit", title: "gizmo on this model" });
      pick.onchange = () => {
        this.selected = id;
        this.viewer.select(this.state.gizmo ? id : null, /** @type {any} */ (this.state.gizmo ?? "translate"));
      };
      return el("li", {}, el("div", { className: "row" }, pick, visible, node.name || id, opacity));
    }));
    fill($("annotations"), [...scene.annotations.values()].map((a) =>
      el("li", {}, a.text, el("span", { className: "muted" }, ` (${nameOf(a.by)})`))));
    fill($("chat"), live.chat.map((m) => el("li", {}, el("b", {}, nameOf(m.by)), `: ${m.text}`)));
    fill($("people"), [...people.values()].filter((p) => p.online).map((p) =>
      el("li", {}, p.name, el("span", { className: "muted" }, ` ${p.role}`))));
    const chat = $("chat");
    chat.scrollTop = chat.scrollHeight;
    $("session").textContent = this.replay?.name || (this.conn.welcome?.session ?? "");
    $("me").textContent = this.me ? `${nameOf(this.me)} (${this.role})` : "";
    enableControls(edit, STAGE.has(this.role ?? ""));
    if (!edit && this.viewer.selected) this.viewer.select(null);
  }

  /**
   * Choose the level of detail once the models being loaded now are in (auto mode only), and
   * look again a few seconds later: the first passes after a load run partly unoptimised, so
   * the second look may only raise n.
   */
  requestAutoDetail() {
    window.clearTimeout(this.autoRecheck);
    if (!this.state.auto || this.autoPending) return;
    this.autoPending = true;
    window.setTimeout(() => {
      this.autoPending = false;
      this.chooseDetail(false);
      this.autoRecheck = window.setTimeout(() => this.chooseDetail(true), AUTO_RECHECK_MS);
    }, 50);
  }

  /** @param {boolean} raiseOnly */
  chooseDetail(raiseOnly) {
    if (!this.state.auto || this.viewer.nodes.size === 0) return;
    const choice = this.viewer.affordableDetail(AUTO_DETAIL_MS);
    if (raiseOnly && choice.n <= this.viewer.n) return;
    this.detail = choice;
    if (choice.n !== this.viewer.n) this.applyTessellation(choice.n);
  }

  /** @param {number} n */
  applyTessellation(n) {
    this.state.n = n;
    $("lod").value = String(n);
    this.viewer.setTessellation(n);
    this.updateOverlays();
    this.showTriangles();
  }

  showTriangles() {
    $("tris").textContent = `${this.viewer.triangleCount().toLocaleString("en")} triangles`;
  }

  /**
   * @param {string} status
   * @param {string} detail
   */
  onStatus(status, detail) {
    this.status = status;
    const badge = $("status");
    badge.dataset.state = status;
    badge.textContent = detail ? `${status} ${detail}` : status;
    if (status === "closed" && detail) toast(userMessage(closeCode(detail)));
    if (status === "live") this.loadSession();
  }

  // -- ephemeral lane ------------------------------------------------------------------------
  /** @param {any} f */
  onEph(f) {
    const role = this.scene?.participants.get(f.by)?.role ?? "";
    if (f.kind === "pointer") {
      if (f.anchor) this.pointers.set(f.by, f.anchor);
      else this.pointers.delete(f.by);
      this.updateOverlays();
    } else if (f.kind === "drag") {
      if (f.end) this.drags.delete(`${f.by}|${f.node}`);
      else this.drags.set(`${f.by}|${f.node}`, f.transform);
      this.updateMatrices();
      this.viewer.render();
    } else if (f.kind === "follow" && STAGE.has(role)) {
      this.state.follow = f.on;
      $("follow").checked = f.on;
    } else if (f.kind === "camera" && this.state.follow && STAGE.has(role)) {
      const cam = this.viewer.camera;
      this.applyingCamera = true;
      cam.position.fromArray(f.eye);
      cam.up.fromArray(f.up);
      cam.fov = f.fov;
      cam.updateProjectionMatrix();
      this.viewer.orbit.target.fromArray(f.target);
      this.viewer.orbit.update();
      this.applyingCamera = false;
      this.viewer.render();
    }
  }

  sendCamera() {
    if (this.applyingCamera || !STAGE.has(this.role ?? "")) return;
    const cam = this.viewer.camera;
    this.conn.ephemeral({
      kind: "camera",
      eye: cam.position.toArray(),
      target: this.viewer.orbit.target.toArray(),
      up: cam.up.toArray(),
      fov: cam.fov,
    });
  }

  /**
   * The gizmo moved the selected node: show it at once, stream the pose on the ephemeral lane,
   * and commit the final pose as one durable op when the drag ends.
   * @param {boolean} end
   */
  onGizmo(end) {
    const id = this.viewer.selected;
    const scene = this.shown;
    if (!id || !scene?.nodes.has(id)) return;
    this.viewer.proxy.updateMatrix();
    const transform = this.localTransform(id, rowsFromMatrix(this.viewer.proxy.matrix));
    this.localDrag = { node: id, transform };
    this.updateMatrices();
    if (!end) {
      this.conn.ephemeral({ kind: "drag", node: id, transform });
      return;
    }
    // Others drop the overlay when the op arrives; if it is refused, tell them to drop it now.
    this.api.setTransform(id, transform).catch(() => {
      this.localDrag = null;
      this.conn.ephemeral({ kind: "drag", node: id, transform, end: true });
      this.updateMatrices();
    });
  }

  /**
   * The node transform that puts a node's world matrix at `world` (parent and track poses
   * at the current playback position taken out).
   * @param {string} id
   * @param {number[]} world
   */
  localTransform(id, world) {
    const scene = /** @type {Scene} */ (this.shown);
    const node = /** @type {import("./scene.js").SceneNode} */ (scene.nodes.get(id));
    const t = playbackPosition(scene, this.conn.serverTime());
    let pose = IDENTITY;
    for (const [, track] of sortedEntries(scene.tracks)) if (track.node === id) pose = matmul(pose, trackPose(track, t));
    const parent = node.parent === null ? IDENTITY : nodeMatrix(scene, node.parent, this.conn.serverTime());
    const m = matrixFromRows(parent).invert().multiply(matrixFromRows(world)).multiply(matrixFromRows(pose).invert());
    return rowsFromMatrix(m);
  }

  // -- input ---------------------------------------------------------------------------------
  wire() {
    const canvas = this.viewer.canvas;
    $("lod").oninput = () => this.api.setTessellation(Number($("lod").value));
    $("lod-auto").onchange = () => this.api.setAutoDetail($("lod-auto").checked);
    for (const radio of document.querySelectorAll('input[name="tool"]')) {
      radio.addEventListener("change", (e) => (this.state.tool = /** @type {HTMLInputElement} */ (e.target).value));
    }
    $("follow").onchange = () => (this.state.follow = $("follow").checked);
    const gizmo = (/** @type {string | null} */ mode) => {
      this.state.gizmo = mode;
      this.viewer.select(mode ? (this.selected ?? [...this.viewer.nodes.keys()][0] ?? null) : null, /** @type {any} */ (mode ?? "translate"));
      if (mode && STAGE.has(this.role ?? "")) this.conn.ephemeral({ kind: "follow", on: true });
    };
    $("gizmo-move").onclick = () => gizmo("translate");
    $("gizmo-rotate").onclick = () => gizmo("rotate");
    $("gizmo-off").onclick = () => gizmo(null);
    $("play").onclick = () => this.togglePlay().catch(() => {});
    // A replay's scrubber previews locally while dragged and sends one seek on release.
    $("seek").oninput = () => {
      if (!this.replay) return;
      this.replay.preview = Number($("seek").value);
      this.updateMatrices();
    };
    $("seek").onchange = () => {
      const replay = this.replay;
      this.api.seek(Number($("seek").value)).catch(() => {}).finally(() => {
        if (replay) replay.preview = null;
        this.updateMatrices();
      });
    };
    $("rate").onchange = () => this.api.setRate(Number($("rate").value)).catch(() => {});
    $("chat-form").onsubmit = (/** @type {Event} */ e) => {
      e.preventDefault();
      const text = $("chat-text").value;
      if (text.trim()) this.api.chat(text).then(() => ($("chat-text").value = "")).catch(() => {});
    };
    $("incise-done").onclick = () => this.finishIncision();
    let down = { x: 0, y: 0 };
    canvas.addEventListener("pointerdown", (e) => (down = { x: e.clientX, y: e.clientY }));
    canvas.addEventListener("pointerup", (e) => {
      if (Math.hypot(e.clientX - down.x, e.clientY - down.y) > 4 || this.viewer.gizmo.dragging) return;
      this.click(e.clientX, e.clientY);
    });
    const pointer = throttle(60, () => {
      const hit = this.last ? this.viewer.pick(this.last.x, this.last.y) : null;
      this.conn.ephemeral({ kind: "pointer", anchor: hit ? [hit.node, hit.patch, hit.u, hit.v] : null });
    });
    canvas.addEventListener("pointermove", (e) => {
      this.last = { x: e.clientX, y: e.clientY };
      pointer();
    });
  }

  /**
   * @param {number} x
   * @param {number} y
   */
  click(x, y) {
    if (this.state.tool === "orbit") return;
    const hit = this.viewer.pick(x, y);
    if (!hit) return;
    if (this.state.tool === "annotate") {
      const text = $("note").value.trim() || "Note";
      this.api.annotate(hit.node, hit.patch, hit.u, hit.v, text).catch(() => {});
    } else {
      if (this.draft.length && this.draft[0].node !== hit.node) this.draft = [];
      this.draft.push(hit);
      this.updateOverlays();
    }
  }

  /** Play or pause; a replay plays once (from the start when it is at its end). */
  async togglePlay() {
    const scene = this.scene;
    if (scene?.playback.current[0]) return this.api.pause();
    const replay = this.replay;
    if (!replay) return this.api.play({ loop: true });
    if (replay.position >= replay.duration) await this.api.seek(0);
    return this.api.play();
  }

  finishIncision() {
    const draft = this.draft;
    this.draft = [];
    this.updateOverlays();
    if (draft.length < 2) return;
    this.api.addIncision(draft[0].node, draft.map((p) => [p.patch, p.u, p.v])).catch(() => {});
  }

  // -- scripting API -------------------------------------------------------------------------
  /** window.latticeApp: documented in docs/web-client.md. */
  makeApi() {
    const app = this;
    const id = (/** @type {string} */ prefix) => `${prefix}-${Date.now().toString(36)}${Math.random().toString(36).slice(2, 6)}`;
    return {
      /** Plain summary of the connection and the mirrored scene. */
      state() {
        const live = app.scene;
        const s = app.shown;
        const t = app.conn.serverTime();
        const replay = app.replay;
        return {
          status: app.status,
          synced: app.conn.synced,
          session: app.conn.welcome?.session ?? null,
          participant: app.me,
          role: app.role,
          epoch: app.conn.epoch,
          seq: app.conn.seq,
          n: app.viewer.n,
          auto: app.state.auto,
          triangles: app.viewer.triangleCount(),
          frames: app.viewer.frames,
          shown: [...app.viewer.nodes.keys()],
          building: [...app.entries.values()].filter((e) => !e.surface).length,
          nodes: s ? Object.fromEntries([...s.nodes].map(([k, n]) => [k, {
            name: n.name, model: n.model, opacity: n.opacity, visible: n.visible, transform: n.transform,
          }])) : {},
          annotations: s ? [...s.annotations].map(([k, a]) => ({ id: k, anchor: a.anchor, text: a.text, by: a.by })) : [],
          incisions: s ? [...s.incisions].map(([k, i]) => ({ id: k, node: i.node, points: i.points })) : [],
          chat: live ? live.chat.map((m) => ({ by: m.by, text: m.text })) : [],
          participants: live ? Object.fromEntries(live.participants) : {},
          playback: live && !replay ? { playing: live.playback.current[0], position: playbackPosition(live, t), duration: trackDuration(live) } : null,
          replay: replay ? {
            sha256: replay.sha256,
            name: replay.name,
            loaded: replay.player !== null,
            duration: replay.duration,
            position: live ? transportPosition(live.playback, t, replay.duration) : 0,
            playing: live ? segmentAt(live.playback, t)[0] : false,
            rate: live ? segmentAt(live.playback, t)[2] : 1,
            seq: replay.player?.seq ?? null,
            ops: replay.player?.nOps ?? null,
            hash: replay.player?.sceneHash() ?? null,
            damage: replay.damage,
            changedAt: replay.changedAt,
          } : null,
          pointers: Object.fromEntries(app.pointers),
          drags: Object.fromEntries(app.drags),
          camera: {
            eye: app.viewer.camera.position.toArray(),
            target: app.viewer.orbit.target.toArray(),
            fov: app.viewer.camera.fov,
          },
          follow: app.state.follow,
        };
      },
      sceneHash: () => (app.scene ? sceneHash(app.scene) : null),
      /** Compare with the server's hash now: true, false (resync requested) or null. */
      verifyHash: () => app.verify(),
      serverTime: () => app.conn.serverTime(),
      /** @param {string} node @param {number} opacity */
      setOpacity: (node, opacity) => app.submit({ type: "node.opacity", node, opacity }),
      /** @param {string} node @param {boolean} visible */
      setVisible: (node, visible) => app.submit({ type: "node.visibility", node, visible }),
      /** @param {string} node @param {number[]} transform row-major 4x4 */
      setTransform: (node, transform) => app.submit({ type: "node.transform", node, transform }),
      /**
       * @param {string} node @param {number} patch @param {number} u @param {number} v
       * @param {string} text
       */
      annotate: (node, patch, u, v, text) =>
        app.submit({ type: "annotation.add", annotation: id("a"), anchor: [node, patch, u, v], text }),
      /** @param {string} node @param {number[][]} points [patch, u, v] each @param {boolean} [closed] */
      addIncision: (node, points, closed = false) =>
        app.submit({ type: "incision.add", incision: id("i"), node, points, closed }),
      /** @param {string} text */
      chat: (text) => app.submit({ type: "chat.post", text }),
      /** @param {{loop?: boolean}} [options] */
      play: (options = {}) => app.submit({ type: "playback.play", ...options }),
      pause: () => app.submit({ type: "playback.pause" }),
      /** @param {number} position seconds */
      seek: (position) => app.submit({ type: "playback.seek", position }),
      /** @param {number} rate */
      setRate: (rate) => app.submit({ type: "playback.rate", rate }),
      /** @param {number} n tessellation number, 1..64 (turns the automatic level of detail off) */
      setTessellation(n) {
        if (!Number.isInteger(n) || n < 1 || n > 64) throw new RangeError(`n=${n} is not an integer in 1..64`);
        app.state.auto = false;
        $("lod-auto").checked = false;
        app.applyTessellation(n);
        return app.viewer.triangleCount();
      },
      /**
       * Automatic level of detail on or off; on, it chooses now (within 50 ms) and whenever
       * models come or go.
       * @param {boolean} on
       */
      setAutoDetail(on) {
        app.state.auto = on;
        $("lod-auto").checked = on;
        if (on) app.detail = null;
        app.requestAutoDetail();
      },
      /** The automatic level of detail: on or off, and its last choice with its figures. */
      detail: () => ({ auto: app.state.auto, n: app.viewer.n, choice: app.detail }),
      triangleCount: () => app.viewer.triangleCount(),
      /** @param {number} x @param {number} y client pixels */
      pick: (x, y) => app.viewer.pick(x, y),
      /**
       * A surface anchor in the node's frame: exact (evaluated) and as rendered at the current n.
       * @param {string} node @param {number} patch @param {number} u @param {number} v
       */
      surfacePoint(node, patch, u, v) {
        const view = app.viewer.nodes.get(node);
        if (!view) return null;
        const exact = Array.from(view.surface.evaluate([patch], [u], [v]).points);
        const shown = app.viewer.surfacePoint(view, { patch, u, v }, new Vector3(), 0);
        return { exact, rendered: [shown.x, shown.y, shown.z], diagonal: view.diagonal };
      },
      /** renderer.info: GPU memory held and the last frame's draw calls. */
      rendererInfo: () => ({ ...app.viewer.renderer.info.memory, ...app.viewer.renderer.info.render }),
      /**
       * Time in ms to re-tessellate every shown node at n with the cached plan (warm): new
       * lattice positions, then positions and normals into existing buffers, as a drag does.
       */
      timeTessellation(/** @type {number} */ n, repeat = 5) {
        const times = [];
        const targets = [...app.viewer.nodes.values()].map((view) => {
          const count = 3 * view.surface.plan(n).nSplit;
          return { surface: view.surface, positions: new Float32Array(count), normals: new Float32Array(count) };
        });
        for (let k = 0; k < repeat; k++) {
          const t0 = performance.now();
          for (const { surface, positions, normals } of targets) {
            surface.setVertices(surface.vertices);
            surface.evaluateInto(n, positions, normals);
          }
          times.push(performance.now() - t0);
        }
        return times;
      },
      /**
       * Drive the gizmo as a pointer drag would: put the node's world matrix at `world`
       * (row-major), streaming it on the ephemeral lane; with `end`, commit it as one op.
       * @param {string} node @param {number[]} world @param {boolean} [end]
       */
      drag(node, world, end = false) {
        app.selected = node;
        app.viewer.select(node, "translate");
        matrixFromRows(world).decompose(app.viewer.proxy.position, app.viewer.proxy.quaternion, app.viewer.proxy.scale);
        app.onGizmo(end);
      },
      /**
       * Orbit the camera to look at `target` from `eye` (as a mouse drag would).
       * @param {number[]} eye @param {number[]} target
       */
      lookAt(eye, target) {
        app.viewer.camera.position.fromArray(eye);
        app.viewer.orbit.target.fromArray(target);
        app.viewer.orbit.update();
      },
      leave: () => app.conn.close(),
    };
  }
}

/**
 * @param {[string, number, number, number]} anchor
 */
const anchorPoint = (anchor) => ({ patch: anchor[1], u: anchor[2], v: anchor[3] });

/**
 * Base weights with a node's overrides.
 * @param {Float64Array} base
 * @param {Map<number, number>} overrides
 */
function withOverrides(base, overrides) {
  const out = base.slice();
  for (const [i, w] of overrides) out[i] = w;
  return out;
}

/**
 * The error code of a final close ("4003: kicked" -> forbidden...).
 * @param {string} detail
 */
function closeCode(detail) {
  const code = Number.parseInt(detail, 10);
  return { 4001: "bad_token", 4003: "kicked", 4004: "no_session" }[code] ?? detail;
}

const app = new App();
/** @type {any} */ (window).latticeApp = app.api;
