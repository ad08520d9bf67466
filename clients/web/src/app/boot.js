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
import { bootParts, clientId, encodeSimpleMap, linkToken, socketUrl, workerUrl } from "./link.js";

/**
 * @typedef {import("./link.js").EarlySocket} EarlySocket
 * @typedef {import("./link.js").EarlyWorker} EarlyWorker
 */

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
