// The model worker: runs the cold path of every model (prepare.js) off the page's main thread.
// boot.js starts it with the page and hands it the socket's first frames, so the models sent
// inline are rounded while the view's bundle is still downloading; the page asks for the others.
//
//   to the worker:   {t: "frame", data: ArrayBuffer}  a socket message (the models frame counts)
//                    {t: "prepare", sha, bytes}       a model fetched or taken from a recording
//   from the worker: {t: "preparing", sha}            it has the model and is working on it
//                    {t: "prepared", model}           a PreparedModel
//                    {t: "failed", sha, message}
// Each model is prepared once, whoever asks first; a request for one already started is ignored
// (its result comes, or came, once).

import { decode } from "@msgpack/msgpack";

import { prepareModel } from "./prepare.js";

/** @type {Set<string>} */
const started = new Set();
/** @type {[string, Uint8Array][]} waiting, smallest first */
const queue = [];
let busy = false;

/**
 * @param {string} sha
 * @param {Uint8Array} bytes
 */
function want(sha, bytes) {
  if (started.has(sha)) return;
  started.add(sha);
  postMessage({ t: "preparing", sha });
  queue.push([sha, bytes]);
  queue.sort((a, b) => a[1].length - b[1].length);
  if (!busy) setTimeout(drain, 0);
  busy = true;
}

/** One model per task, so that requests that come meanwhile are seen. */
function drain() {
  const next = queue.shift();
  if (!next) {
    busy = false;
    return;
  }
  const [sha, bytes] = next;
  try {
    postMessage({ t: "prepared", model: prepareModel(sha, bytes) });
  } catch (err) {
    postMessage({ t: "failed", sha, message: err instanceof Error ? err.message : String(err) });
  }
  setTimeout(drain, 0);
}

self.onmessage = (/** @type {MessageEvent} */ event) => {
  const m = event.data;
  if (m?.t === "prepare" && typeof m.sha === "string" && m.bytes instanceof Uint8Array) want(m.sha, m.bytes);
  else if (m?.t === "frame" && m.data instanceof ArrayBuffer) {
    let frame;
    try {
      frame = /** @type {any} */ (decode(new Uint8Array(m.data)));
    } catch {
      return; // the page reports undecodable frames; here they only cannot carry models
    }
    if (frame?.t !== "models" || !Array.isArray(frame.models)) return;
    for (const entry of frame.models) {
      if (typeof entry?.sha256 === "string" && entry.data instanceof Uint8Array) want(entry.sha256, entry.data);
    }
  }
};
