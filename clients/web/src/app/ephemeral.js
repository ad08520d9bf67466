// The ephemeral lane (docs/protocol.md): others' pointers and gizmo drags shown as they come,
// cameras and follow frames handed to follow.js, and this page's own camera and drags
// streamed. Nothing here is durable; a drag ends in one node.transform op.

import { matmul, nodeMatrix, playbackPosition, sortedEntries, trackPose } from "./scene.js";
import { matrixFromRows, rowsFromMatrix } from "./viewer.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {import("./scene.js").SceneNode} SceneNode
 */

const IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];

export class Ephemeral {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, [string, number, number, number]>} participant -> surface anchor */
    this.pointers = new Map();
    /** @type {Map<string, number[]>} key "by|node" -> node transform being dragged */
    this.drags = new Map();
    /** @type {{node: string, transform: number[]} | null} this page's drag, until its op lands */
    this.localDrag = null;
  }

  /** Node transforms that drags override now (others' and this page's), by node. */
  overrides() {
    /** @type {Map<string, number[]>} */
    const override = new Map();
    for (const [key, m] of this.drags) override.set(key.slice(key.indexOf("|") + 1), m);
    if (this.localDrag) override.set(this.localDrag.node, this.localDrag.transform);
    return override;
  }

  /**
   * A durable record arrived: a node.transform ends the drag of its author on that node.
   * @param {any} record
   */
  committed(record) {
    if (record.type !== "node.transform") return;
    this.drags.delete(`${record.by}|${record.node}`);
    if (record.by === this.app.me && this.localDrag?.node === record.node) this.localDrag = null;
  }

  /** @param {any} f an ephemeral frame from the server */
  receive(f) {
    const app = this.app;
    if (f.kind === "pointer") {
      if (f.anchor) this.pointers.set(f.by, f.anchor);
      else this.pointers.delete(f.by);
      app.requestRefresh();
    } else if (f.kind === "drag") {
      if (f.end) this.drags.delete(`${f.by}|${f.node}`);
      else this.drags.set(`${f.by}|${f.node}`, f.transform);
      app.updateMatrices();
      app.viewer.render();
    } else if (f.kind === "camera" || f.kind === "follow" || f.kind === "following") {
      app.follow.receive(f);
    }
  }

  /** Stream this page's camera when it leads the view (follow.js). */
  sendCamera() {
    const app = this.app;
    if (!app.follow.leads || !app.permissions.maySend(app.role, "camera")) return;
    const cam = app.viewer.camera;
    app.conn.ephemeral({
      kind: "camera",
      eye: cam.position.toArray(),
      target: app.viewer.orbit.target.toArray(),
      up: cam.up.toArray(),
      fov: cam.fov,
    });
  }

  /**
   * The gizmo moved the selected node: show it at once, stream the pose on the ephemeral lane,
   * and commit the final pose as one durable op when the drag ends.
   * @param {boolean} end
   */
  gizmo(end) {
    const app = this.app;
    const id = app.viewer.selected;
    const scene = app.shown;
    if (!id || !scene?.nodes.has(id)) return;
    const transform = this.localTransform(id, app.viewer.gizmoWorld());
    this.localDrag = { node: id, transform };
    app.updateMatrices();
    if (!end) {
      app.conn.ephemeral({ kind: "drag", node: id, transform });
      return;
    }
    // Others drop the overlay when the op arrives; if it is refused, tell them to drop it now.
    app.api.setTransform(id, transform).catch(() => {
      this.localDrag = null;
      app.conn.ephemeral({ kind: "drag", node: id, transform, end: true });
      app.updateMatrices();
    });
  }

  /**
   * The node transform that puts a node's world matrix at `world` (parent and track poses
   * at the current playback position taken out).
   * @param {string} id
   * @param {number[]} world
   */
  localTransform(id, world) {
    const app = this.app;
    const scene = /** @type {Scene} */ (app.shown);
    const node = /** @type {SceneNode} */ (scene.nodes.get(id));
    const t = playbackPosition(scene, app.conn.serverTime());
    let pose = IDENTITY;
    for (const [, track] of sortedEntries(scene.tracks)) if (track.node === id) pose = matmul(pose, trackPose(track, t));
    const parent = node.parent === null ? IDENTITY : nodeMatrix(scene, node.parent, app.conn.serverTime());
    const m = matrixFromRows(parent).invert().multiply(matrixFromRows(world)).multiply(matrixFromRows(pose).invert());
    return rowsFromMatrix(m);
  }
}
