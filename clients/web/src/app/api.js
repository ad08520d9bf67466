// window.latticeApp: the scripting API of the browser tests and of automation, documented in
// docs/web-client.md. Methods that change the scene send one op and return a Promise of its seq
// once the server has made it durable; a refusal rejects with the protocol's error code.

import { Quaternion, Vector3 } from "three";

import { VIEWS, resetView, standardView } from "./camera.js";
import { formatMeasurement, measurementValue } from "./measure.js";
import { trailPath, trailsOf } from "./optypes/motion.js";
import { AXES, volumesOf } from "./optypes/volumes.js";
import { committedRate } from "./panels/playback.js";
import { pickAt } from "./picking.js";
import { ANNOTATION_KINDS, nodeMatrix, playbackPosition, sceneHash, trackDuration } from "./scene.js";
import { matrixFromRows, rowsFromMatrix } from "./viewer.js";

/**
 * @param {import("./conference.js").App} app
 */
export function makeApi(app) {
  const IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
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
        locked: s ? [...s.nodes].filter(([, n]) => n.locked).map(([k]) => k) : [],
        annotations: s ? [...s.annotations].map(([k, a]) => ({ id: k, anchor: a.anchor, text: a.text, by: a.by, kind: a.kind, anchors: a.anchors })) : [],
        measurements: s ? [...s.annotations].filter(([, a]) => a.kind !== "note").map(([k, a]) => {
          const m = measurementValue(app, a);
          return { id: k, kind: a.kind, value: m?.value ?? null, units: m?.units ?? null, label: formatMeasurement(m), text: a.text };
        }) : [],
        incisions: s ? [...s.incisions].map(([k, i]) => ({ id: k, node: i.node, points: i.points, closed: i.closed, by: i.by })) : [],
        chat: live ? live.chat.map((m) => ({ by: m.by, text: m.text, ts: m.ts })) : [],
        participants: live ? Object.fromEntries(live.participants) : {},
        playback: live && !replay ? {
          playing: live.playback.current[0], position: playbackPosition(live, t), duration: trackDuration(live), rate: committedRate(app),
        } : null,
        replay: replay ? replay.describe(live, t) : null,
        pointers: Object.fromEntries(app.eph.pointers),
        drags: Object.fromEntries(app.eph.drags),
        camera: {
          eye: app.viewer.camera.position.toArray(),
          target: app.viewer.orbit.target.toArray(),
          fov: app.viewer.camera.fov,
        },
        follow: app.follow.on,
        leader: app.follow.leader(),
        following: Object.fromEntries(app.follow.following),
        editable: app.editable,
        fatal: app.link.fatal,
        tool: app.state.tool,
        selection: app.selection,
        clickThrough: app.state.clickThrough,
        pivot: app.viewer.pivot ? { node: app.viewer.pivot.node, local: app.viewer.pivot.local.toArray() } : null,
        gizmo: app.viewer.selected === null ? null : { node: app.viewer.selected, position: app.viewer.proxy.position.toArray() },
        history: { undo: app.history.done.map((e) => e.label), redo: app.history.undone.map((e) => e.label) },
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
    /**
     * The shown scene's motion trails: each one's node, point (model frame), name, colour, and
     * its path (timeline positions in s, world points in mm, as drawn).
     */
    trails() {
      const scene = app.shown;
      if (!scene) return [];
      return [...trailsOf(scene)].map(([k, t]) => {
        const path = trailPath(scene, k);
        return { id: k, node: t.node, point: t.point, name: t.name, color: t.color, times: path.times, points: Array.from(path.points) };
      });
    },
    /**
     * A node's world matrix (row-major) at a server time (default now): parents, transform and
     * tracks at the shared playback position then, as every page computes it.
     * @param {string} node @param {number} [serverTime]
     */
    nodeMatrix: (node, serverTime) => {
      const scene = /** @type {import("./scene.js").Scene} */ (app.shown);
      return nodeMatrix(scene, node, serverTime ?? app.conn.serverTime());
    },
    /**
     * What the last frame drew: its server time and a node's matrix as the view holds it.
     * @param {string} node
     */
    frameMatrix(node) {
      const view = app.viewer.nodes.get(node);
      return view ? { time: app.frameTime, matrix: rowsFromMatrix(view.group.matrix) } : null;
    },
    /**
     * @param {string} node @param {number[]} point model frame (mm) @param {string} [name]
     * @param {number[]} [color] rgb in [0, 1]
     */
    addTrail: (node, point, name = "", color) =>
      app.submit({ type: "trail.add", trail: id("t"), node, point, name, ...(color ? { color } : {}) }),
    /** @param {string} trail */
    removeTrail: (trail) => app.submit({ type: "trail.remove", trail }),
    sceneHash: () => (app.scene ? sceneHash(app.scene) : null),
    /** Compare with the server's hash now: true, false (resync requested) or null. */
    verifyHash: () => app.verify(),
    serverTime: () => app.conn.serverTime(),
    /** @param {string} node @param {number} opacity */
    setOpacity: (node, opacity) => app.history.edit({ type: "node.opacity", node, opacity }),
    /** @param {string} node @param {boolean} visible */
    setVisible: (node, visible) => app.history.edit({ type: "node.visibility", node, visible }),
    /** @param {string} node @param {number[]} transform row-major 4x4 */
    setTransform: (node, transform) => app.history.edit({ type: "node.transform", node, transform }),
    /** @param {string} node @param {boolean} locked clicks pass through a locked node */
    setLock: (node, locked) => app.history.edit({ type: "node.lock", node, locked }),
    /**
     * Put a model back in the pose it was built in (identity transform); every shown model
     * when none is named. One op per model, undone together; resolves with the last seq.
     * @param {string} [node]
     */
    resetModel(node) {
      const scene = app.scene;
      const ids = node === undefined ? [...(scene?.nodes.keys() ?? [])] : [node];
      const ops = ids.map((id) => ({ type: "node.transform", node: id, transform: IDENTITY }));
      return app.history.edits(ops, node === undefined ? "reset of every model" : `reset of ${node}`);
    },
    /**
     * @param {string} node @param {number} patch @param {number} u @param {number} v
     * @param {string} text
     */
    annotate: (node, patch, u, v, text) =>
      app.history.edit({ type: "annotation.add", annotation: id("a"), anchor: [node, patch, u, v], text }),
    /**
     * A measurement: kind "distance" (2 anchors) or "angle" (3, the angle at the second), each
     * [node, patch, u, v]; `text` an optional label.
     * @param {"distance" | "angle"} kind @param {[string, number, number, number][]} anchors
     * @param {string} [text]
     */
    measure(kind, anchors, text = "") {
      const count = /** @type {Record<string, number>} */ (ANNOTATION_KINDS)[kind];
      if (!count || anchors.length !== count + 1) throw new RangeError(`a ${kind} takes ${count + 1} anchors, not ${anchors.length}`);
      return app.history.edit({ type: "annotation.add", annotation: id("m"), anchor: anchors[0], text, kind, anchors: anchors.slice(1) });
    },
    /**
     * @param {string} annotation
     * @param {{text?: string, anchor?: [string, number, number, number], anchors?: [string, number, number, number][]}} change
     */
    editAnnotation: (annotation, change) => app.history.edit({ type: "annotation.edit", annotation, ...change }),
    /** @param {string} annotation */
    removeAnnotation: (annotation) => app.history.edit({ type: "annotation.remove", annotation }),
    /** @param {string} node @param {number[][]} points [patch, u, v] each @param {boolean} [closed] */
    addIncision: (node, points, closed = false) =>
      app.history.edit({ type: "incision.add", incision: id("i"), node, points, closed }),
    /** @param {string} incision @param {{points?: number[][], closed?: boolean}} change */
    editIncision: (incision, change) => app.history.edit({ type: "incision.edit", incision, ...change }),
    /** @param {string} incision */
    removeIncision: (incision) => app.history.edit({ type: "incision.remove", incision }),
    /** Undo this page's newest edit (a new op); resolves with its seq, or null if none. */
    undo: () => app.history.undo(),
    /** Redo the newest undone edit; resolves with its seq, or null if none. */
    redo: () => app.history.redo(),
    /**
     * What a click at page pixel (x, y) would mark: {node, patch, u, v, point (world)} or null.
     * @param {number} x @param {number} y
     */
    pickAt: (x, y) => pickAt(app, x, y),
    /** @param {number} opacity models fainter than this let clicks through (this page) */
    setClickThrough(opacity) {
      if (!(opacity >= 0 && opacity <= 1)) throw new RangeError(`opacity=${opacity} is not in [0, 1]`);
      app.state.clickThrough = opacity;
      app.requestRefresh();
    },
    /** @param {string} tool orbit, annotate, incise, distance, angle, place, pivot, trail */
    setTool(tool) {
      app.state.tool = tool;
      app.draft = [];
      app.requestRefresh();
    },
    /**
     * Select a mark (null clears); with `fly`, fly the camera to it (resolves on arrival).
     * @param {string | null} mark @param {boolean} [fly]
     */
    selectMark: (mark, fly = false) => app.selectMark(mark, fly),
    /**
     * The gizmo turns `node` about a world point (null, null: about the node's centre).
     * @param {string | null} node @param {number[] | null} point
     */
    setPivot(node, point) {
      app.viewer.setPivot(node, point);
      app.requestRefresh();
    },
    /** @param {keyof typeof VIEWS} name anterior, posterior, left, right, superior, inferior */
    view(name) {
      if (!(name in VIEWS)) throw new RangeError(`view=${name} is not one of ${Object.keys(VIEWS).join(", ")}`);
      app.follow.userMoved();
      return standardView(app, name);
    },
    resetView() {
      app.follow.userMoved();
      resetView(app);
    },
    /** @param {boolean} on follow the presenter's camera */
    setFollow: (on) => app.follow.set(on),
    /** @param {string} participant @param {string} role */
    grant: (participant, role) => app.submit({ type: "role.grant", participant, role }),
    /** @param {string} participant */
    revoke: (participant) => app.submit({ type: "role.revoke", participant }),
    /** @param {string} participant */
    kick: (participant) => app.submit({ type: "participant.kick", participant }),
    /** Resolves (with the frame count) once a frame drawn after this call is on screen. */
    redraw() {
      app.requestRefresh();
      return new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(() => resolve(app.viewer.frames))));
    },
    /**
     * Where an anchor is drawn: client pixels [x, y] of its point on the current tessellation,
     * or null when its node is not shown.
     * @param {[string, number, number, number]} anchor
     */
    screenPoint(anchor) {
      const view = app.viewer.nodes.get(anchor[0]);
      if (!view) return null;
      app.updateMatrices();
      app.viewer.scene.updateMatrixWorld();
      const p = app.viewer.surfacePoint(view, { patch: anchor[1], u: anchor[2], v: anchor[3] }, new Vector3(), 0);
      return this.screenOf(p.applyMatrix4(view.group.matrixWorld).toArray());
    },
    /**
     * Client pixels [x, y] of a world point in the current view.
     * @param {number[]} point
     */
    screenOf(point) {
      app.viewer.camera.updateMatrixWorld();
      const p = new Vector3().fromArray(point).project(app.viewer.camera);
      const box = app.viewer.canvas.getBoundingClientRect();
      return [box.left + ((p.x + 1) / 2) * box.width, box.top + ((1 - p.y) / 2) * box.height];
    },
    /** Labels drawn over the view: {key, text, x, y (client pixels of their anchor), hidden, behind}. */
    labels() {
      const box = app.viewer.canvas.getBoundingClientRect();
      return [...document.querySelectorAll("#labels .label")].map((node) => {
        const el = /** @type {HTMLElement} */ (node);
        const m = /translate\(([-\d.]+)px, ([-\d.]+)px\)/.exec(el.style.transform);
        return {
          mark: el.dataset.mark ?? null,
          text: el.textContent,
          x: m ? box.left + Number(m[1]) : null,
          y: m ? box.top + Number(m[2]) : null,
          hidden: el.hidden,
          behind: el.classList.contains("behind"),
        };
      });
    },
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
    rendererInfo: () => ({
      ...app.viewer.renderer.info.memory,
      ...app.viewer.renderer.info.render,
      programs: (app.viewer.renderer.info.programs ?? []).map((p) => p.name),
    }),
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
      app.viewer.setGizmoWorld(world);
      app.eph.gizmo(end);
    },
    /**
     * Drive the rotate gizmo as a drag on one of its rings would: turn the node by `degrees`
     * about a world axis through the gizmo (the node's centre, or the pivot set with
     * setPivot), streaming it; with `end`, commit it as one op.
     * @param {string} node @param {number[]} axis @param {number} degrees @param {boolean} [end]
     */
    turn(node, axis, degrees, end = false) {
      if (app.viewer.selected !== node || app.viewer.mode !== "rotate") {
        app.selected = node;
        app.viewer.select(node, "rotate");
      }
      const turn = new Quaternion().setFromAxisAngle(new Vector3(...axis).normalize(), (degrees * Math.PI) / 180);
      app.viewer.proxy.quaternion.premultiply(turn);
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
    leave() {
      app.leaving = true;
      app.conn.close();
    },
  };
}