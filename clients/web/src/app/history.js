// Undo and redo of this page's own edits. Every edit the page sends through `edit` remembers
// the op that puts back what the scene held just before it (the inverse); undo sends that
// inverse as a new op, and redo sends the edit again. So undo and redo are ordinary ops: they
// sync, are logged and replay like any edit, and an undo restores the previous values even
// when someone else changed something else meanwhile (last writer wins, as for any edit).
// Undo covers the content edits a user makes here (node display and pose, locks, annotations,
// measurements, incisions); playback, chat and roles are not edits to take back.

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {{label: string, forward: any[], inverse: any[]}} Entry  the ops of one step, each way
 */

/** Entries kept each way. */
const DEPTH = 100;

/**
 * The op that undoes `op` on `scene` (the scene just before it), or null when it cannot be
 * undone (the target does not exist, or the type is not an edit).
 * @param {Scene} scene
 * @param {any} op
 * @returns {any | null}
 */
export function inverseOf(scene, op) {
  const node = op.node === undefined ? undefined : scene.nodes.get(op.node);
  switch (op.type) {
    case "node.transform":
      return node ? { type: op.type, node: op.node, transform: [...node.transform] } : null;
    case "node.opacity":
      return node ? { type: op.type, node: op.node, opacity: node.opacity } : null;
    case "node.visibility":
      return node ? { type: op.type, node: op.node, visible: node.visible } : null;
    case "node.color":
      return node ? { type: op.type, node: op.node, color: [...node.color] } : null;
    case "node.lock":
      return node ? { type: op.type, node: op.node, locked: node.locked } : null;
    case "annotation.add":
      return { type: "annotation.remove", annotation: op.annotation };
    case "annotation.edit": {
      const a = scene.annotations.get(op.annotation);
      if (!a) return null;
      const back = { type: op.type, annotation: op.annotation };
      if (op.text !== undefined) Object.assign(back, { text: a.text });
      if (op.anchor !== undefined) Object.assign(back, { anchor: [...a.anchor] });
      if (op.anchors !== undefined) Object.assign(back, { anchors: a.anchors.map((x) => [...x]) });
      return back;
    }
    case "annotation.remove": {
      const a = scene.annotations.get(op.annotation);
      if (!a) return null;
      const add = { type: "annotation.add", annotation: op.annotation, anchor: [...a.anchor], text: a.text };
      return a.kind === "note" ? add : { ...add, kind: a.kind, anchors: a.anchors.map((x) => [...x]) };
    }
    case "incision.add":
      return { type: "incision.remove", incision: op.incision };
    case "incision.edit": {
      const i = scene.incisions.get(op.incision);
      if (!i) return null;
      const back = { type: op.type, incision: op.incision };
      if (op.points !== undefined) Object.assign(back, { points: i.points.map((p) => [...p]) });
      if (op.closed !== undefined) Object.assign(back, { closed: i.closed });
      return back;
    }
    case "incision.remove": {
      const i = scene.incisions.get(op.incision);
      return i ? { type: "incision.add", incision: op.incision, node: i.node, points: i.points.map((p) => [...p]), closed: i.closed } : null;
    }
    default:
      return null;
  }
}

/**
 * What an edit is, for the Undo button's title.
 * @param {any} op
 */
function describe(op) {
  const what = op.type.split(".")[1];
  const target = op.node ?? op.annotation ?? op.incision ?? "";
  return `${op.type.split(".")[0]} ${what} ${target}`.trim();
}

export class History {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Entry[]} */
    this.done = [];
    /** @type {Entry[]} */
    this.undone = [];
    /** @type {(() => void) | null} */
    this.onChange = null;
  }

  /**
   * Send an edit and remember how to take it back (once it is durable).
   * @param {any} op
   * @returns {Promise<number>} its seq
   */
  edit(op) {
    return this.edits([op], describe(op));
  }

  /**
   * Send several edits as one step of the history (e.g. every model reset at once): one undo
   * takes them all back.
   * @param {any[]} ops
   * @param {string} label
   * @returns {Promise<number>} the seq of the last one
   */
  async edits(ops, label) {
    const scene = this.app.scene;
    const inverse = scene ? ops.map((op) => inverseOf(scene, op)) : [];
    const seqs = await Promise.all(ops.map((op) => this.app.submit(op)));
    if (inverse.length && inverse.every((op) => op !== null)) {
      this.done.push({ label, forward: ops, inverse: inverse.reverse() });
      if (this.done.length > DEPTH) this.done.shift();
      this.undone = [];
      this.onChange?.();
    }
    return Math.max(...seqs);
  }

  /**
   * Undo the newest edit still done: its inverse as a new op. Resolves with its seq, or null
   * when there is nothing to undo.
   * @returns {Promise<number | null>}
   */
  undo() {
    return this.move(this.done, this.undone, "inverse");
  }

  /** Redo the newest undone edit (resolves with its seq, or null). */
  redo() {
    return this.move(this.undone, this.done, "forward");
  }

  /**
   * @param {Entry[]} from
   * @param {Entry[]} to
   * @param {"inverse" | "forward"} side
   */
  async move(from, to, side) {
    const entry = from.pop();
    if (!entry) return null;
    this.onChange?.();
    // If the op is refused (the target was removed meanwhile, the role changed) the entry is
    // dropped; submit has shown why.
    try {
      const seqs = await Promise.all(entry[side].map((op) => this.app.submit(op)));
      to.push(entry);
      return Math.max(...seqs);
    } finally {
      this.onChange?.();
    }
  }
}
