// The first script of the page, about a kilobyte: while the view's bundle (main.js, three.js
// inside) is still downloading, it opens the session's socket, sends `hello` asking for the
// models inline, and starts the model worker (worker.js), which it hands every frame so that
// the models are decoded and rounded meanwhile. What arrives is kept for the page, which takes
// the socket over (connection.js) and the worker (preparer.js). On a slow link that takes the
// socket's handshake, the hello round trip and the models' cold path off the critical path.
//
// build.mjs bundles it on its own (link.js inlined), so the page need not fetch anything else
// before it runs.

import { joinFields } from "./identity.js";
import { bootParts, clientId, linkToken, socketUrl, workerUrl } from "./link.js";

/**
 * @typedef {import("./link.js").EarlySocket} EarlySocket
 * @typedef {import("./link.js").EarlyWorker} EarlyWorker
 */

/**
 * Msgpack of a map with string keys whose values are short strings, small non-negative
 * integers, booleans or null: all a hello holds.
 * @param {Record<string, string | number | boolean | null>} map
 */
export function encodeSimpleMap(map) {
  /** @type {number[]} */
  const out = [];
  const text = (/** @type {string} */ s) => {
    const bytes = new TextEncoder().encode(s);
    if (bytes.length < 32) out.push(0xa0 | bytes.length);
    else if (bytes.length < 256) out.push(0xd9, bytes.length);
    else if (bytes.length < 65536) out.push(0xda, bytes.length >> 8, bytes.length & 255);
    else throw new RangeError(`string of ${bytes.length} bytes`);
    out.push(...bytes);
  };
  const entries = Object.entries(map);
  if (entries.length > 15) throw new RangeError(`map of ${entries.length} entries`);
  out.push(0x80 | entries.length);
  for (const [key, value] of entries) {
    text(key);
    if (value === null) out.push(0xc0);
    else if (typeof value === "boolean") out.push(value ? 0xc3 : 0xc2);
    else if (typeof value === "number" && Number.isInteger(value) && value >= 0 && value < 128) out.push(value);
    else if (typeof value === "string") text(value);
    else throw new RangeError(`${key}=${value} is not encodable here`);
  }
  return new Uint8Array(out);
}

/** Start the worker and open the socket; `window.latticeBoot` holds them until the view takes
 * them over. */
function boot() {
  const token = linkToken();
  if (!token) return;
  const parts = bootParts();
  const url = workerUrl();
  /** @type {Worker | null} */
  let worker = null;
  if (url) {
    try {
      worker = new Worker(url);
      /** @type {EarlyWorker} */
      const early = { worker, messages: [] };
      worker.onmessage = (event) => early.messages.push(event.data);
      parts.worker = early;
    } catch {
      worker = null; // the page prepares the models itself
    }
  }
  // A guest who has yet to give a name joins once the view has asked it (identity.js).
  const fields = joinFields(token);
  if (fields === null) return;
  const address = socketUrl();
  const ws = new WebSocket(address);
  ws.binaryType = "arraybuffer";
  /** @type {EarlySocket} */
  const socket = { ws, url: address, token, client: clientId(), messages: [], closed: null };
  ws.onopen = () => {
    ws.send(encodeSimpleMap({ t: "hello", v: 1, token, client: socket.client, resume: null, inline_models: true, ...fields }));
  };
  ws.onmessage = (event) => {
    if (!(event.data instanceof ArrayBuffer)) return;
    socket.messages.push(event.data);
    worker?.postMessage({ t: "frame", data: event.data });
  };
  ws.onclose = (event) => (socket.closed = event);
  parts.socket = socket;
}

boot();
