// The page's side of the model worker (worker.js): a promise per model of its PreparedModel,
// whether the worker started on it from the socket's first frames (boot.js) or because the page
// asked. Without a worker (it failed to load, or there is none) the page prepares models itself,
// one per task.

import { bootParts, workerUrl } from "./link.js";
import { prepareModel } from "./prepare.js";

/**
 * @typedef {import("./prepare.js").PreparedModel} PreparedModel
 * @typedef {object} Pending
 * @property {Promise<PreparedModel>} promise
 * @property {(m: PreparedModel) => void} resolve
 * @property {(e: Error) => void} reject
 * @property {boolean} asked  the worker has the model (it said so, or the page sent it)
 * @property {boolean} done
 * @property {(() => Promise<Uint8Array>) | null} source  where the page gets the bytes
 */

export class Preparer {
  /**
   * @param {Worker | null} worker
   * @param {any[]} [early] messages the worker sent before the page took it over, in order
   */
  constructor(worker, early = []) {
    /** @type {Worker | null} */
    this.worker = worker;
    /** @type {Map<string, Pending>} */
    this.pending = new Map();
    /** @type {Map<string, Uint8Array>} bytes of the models asked for, until they are prepared */
    this.bytes = new Map();
    for (const message of early) this.receive(message);
    if (worker) {
      worker.onmessage = (event) => this.receive(event.data);
      worker.onerror = () => this.fallBack();
    }
  }

  /**
   * The prepared model: the worker's result for what it has or will have (a model sent inline
   * arrives there too), else prepared from `bytes`.
   * @param {string} sha
   * @param {() => Promise<Uint8Array>} bytes the model's .lat bytes, when they are needed
   * @returns {Promise<PreparedModel>}
   */
  prepare(sha, bytes) {
    const entry = this.entry(sha);
    entry.source ??= bytes;
    if (!entry.asked) this.ask(sha, entry);
    return entry.promise;
  }

  /** @param {string} sha */
  entry(sha) {
    let entry = this.pending.get(sha);
    if (!entry) {
      /** @type {any} */
      const parts = {};
      const promise = new Promise((resolve, reject) => Object.assign(parts, { resolve, reject }));
      entry = { promise, resolve: parts.resolve, reject: parts.reject, asked: false, done: false, source: null };
      this.pending.set(sha, entry);
    }
    return entry;
  }

  /**
   * Get the bytes and send them to the worker (or prepare them here).
   * @param {string} sha
   * @param {Pending} entry
   */
  ask(sha, entry) {
    if (!entry.source) return;
    entry.asked = true;
    entry.source().then((data) => this.send(sha, data), (err) => this.settle(sha, () => entry.reject(err)));
  }

  /**
   * @param {string} sha
   * @param {Uint8Array} data
   */
  send(sha, data) {
    this.bytes.set(sha, data);
    if (this.worker) this.worker.postMessage({ t: "prepare", sha, bytes: data });
    else this.here(sha);
  }

  /** @param {any} m a message of the worker */
  receive(m) {
    if (m?.t === "preparing") this.entry(m.sha).asked = true; // no need to send it the bytes
    else if (m?.t === "prepared") this.settle(m.model.sha, () => this.entry(m.model.sha).resolve(m.model));
    else if (m?.t === "failed") this.settle(m.sha, () => this.entry(m.sha).reject(new Error(m.message)));
  }

  /**
   * @param {string} sha
   * @param {() => void} how
   */
  settle(sha, how) {
    const entry = this.entry(sha);
    if (entry.done) return;
    entry.done = true;
    how();
    this.bytes.delete(sha);
    // A failed model may be asked for again (the page retries on the next scene change).
    entry.promise.catch(() => this.pending.delete(sha));
  }

  /** Prepare a model on the page, in a task of its own. @param {string} sha */
  here(sha) {
    const data = this.bytes.get(sha);
    if (!data) return;
    setTimeout(() => {
      try {
        const model = prepareModel(sha, data);
        this.settle(sha, () => this.entry(sha).resolve(model));
      } catch (err) {
        this.settle(sha, () => this.entry(sha).reject(err instanceof Error ? err : new Error(String(err))));
      }
    }, 0);
  }

  /** The worker failed: what it had in hand is prepared here, and so is everything after. */
  fallBack() {
    this.worker?.terminate();
    this.worker = null;
    for (const [sha, entry] of this.pending) {
      if (entry.done) continue;
      if (this.bytes.has(sha)) this.here(sha);
      else if (entry.source) this.ask(sha, entry);
      else entry.asked = false; // the worker had it from a frame: asked again when wanted
    }
  }
}

/** The page's Preparer: with boot.js's worker (and what it said so far) if it started one, else
 * with a worker of its own, else with none. */
export function takePreparer() {
  const parts = bootParts();
  const early = parts.worker;
  parts.worker = null;
  if (early) return new Preparer(early.worker, early.messages);
  const url = workerUrl();
  let worker = null;
  try {
    worker = url ? new Worker(url) : null;
  } catch {
    worker = null;
  }
  return new Preparer(worker);
}
