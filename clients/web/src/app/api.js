// window.latticeApp: the scripting API of the browser tests and of automation, documented in
// docs/web-client.md. Methods that change the scene send one op and return a Promise of its seq
// once the server has made it durable; a refusal rejects with the protocol's error code.

import { Vector3 } from "three";

import { AXES, volumesOf } from "./optypes/volumes.js";
import { playbackPosition, sceneHash, trackDuration } from "./scene.js";
import { matrixFromRows } from "./viewer.js";

/**
 * @param {import("./conference.js").App} app
 */
export function makeApi(app) {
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
        complete: app.complete,
        completeAt: app.completeAt,
        building: app.surfaces.building,
        nodes: s ? Object.fromEntries([...s.nodes].map(([k, n]) => [k, {
          name: n.name, model: n.model, opacity: n.opacity, visible: n.visible, transform: n.transform,
        }])) : {},
        annotations: s ? [...s.annotations].map(([k, a]) => ({ id: k, anchor: a.anchor, text: a.text, by: a.by })) : [],
        incisions: s ? [...s.incisions].map(([k, i]) => ({ id: k, node: i.node, points: i.points })) : [],
        chat: live ? live.chat.map((m) => ({ by: m.by, text: m.text })) : [],
        participants: live ? Object.fromEntries(live.participants) : {},
        playback: live && !replay ? { playing: live.playback.current[0], position: playbackPosition(live, t), duration: trackDuration(live) } : null,
        replay: replay ? replay.describe(live, t) : null,
        pointers: Object.fromEntries(app.eph.pointers),
        drags: Object.fromEntries(app.eph.drags),
        camera: {
          eye: app.viewer.camera.position.toArray(),
          target: app.viewer.orbit.target.toArray(),
          fov: app.viewer.camera.fov,
        },
        follow: app.state.follow,
        volumes: live ? [...volumesOf(live)].map(([k, v]) => ({
          id: k,
          name: v.name,
          shape: v.shape,
          spacing: [0, 1, 2].map((c) => Math.hypot(v.affine[c], v.affine[4 + c], v.affine[8 + c])),
          presets: Object.fromEntries(v.presets),
          slices: Object.fromEntries(AXES.map((axis) => [axis, { ...v.slices[axis], loaded: app.slices.loaded(k, axis) }])),
        })) : [],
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
    /**
     * Show a volume's slice plane of an anatomical axis at a slice index.
     * @param {string} volume @param {string} axis axial, coronal or sagittal @param {number} index
     */
    showSlice: (volume, axis, index) => app.submit({ type: "volume.slice", volume, axis, index, shown: true }),
    /** @param {string} volume @param {string} axis */
    hideSlice: (volume, axis) => app.submit({ type: "volume.slice", volume, axis, shown: false }),
    /**
     * The grey window of a volume's slices: width and level (centre) in volume units.
     * @param {string} volume @param {number} window @param {number} level
     */
    setWindow: (volume, window, level) => app.submit({ type: "volume.window", volume, window, level }),
    /** @param {number} n tessellation number, 1..64 (turns the automatic level of detail off) */
    setTessellation(n) {
      if (!Number.isInteger(n) || n < 1 || n > 64) throw new RangeError(`n=${n} is not an integer in 1..64`);
      app.detail.set(n);
      return app.viewer.triangleCount();
    },
    /**
     * Automatic level of detail on or off; on, it chooses now (within 50 ms) and whenever
     * models come or go.
     * @param {boolean} on
     */
    setAutoDetail(on) {
      app.detail.setAuto(on);
    },
    /** The automatic level of detail: on or off, and its last choice with its figures. */
    detail: () => ({ auto: app.state.auto, n: app.viewer.n, choice: app.detail.choice }),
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
      app.eph.gizmo(end);
    },
    /**
     * Orbit the camera to look at `target` from `eye` (as a mouse drag would).
     * @param {number[]} eye @param {number[]} target
     */
    lookAt(eye, target) {
      app.viewer.framed = true; // models that load later keep this view
      app.viewer.camera.position.fromArray(eye);
      app.viewer.orbit.target.fromArray(target);
      app.viewer.orbit.update();
    },
    leave: () => app.conn.close(),
  };
}