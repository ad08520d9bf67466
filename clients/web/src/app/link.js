// Where the page's session is (the link's token, the socket's URL, this page's client id), and
// what boot.js started for it before the view loaded (`window.latticeBoot`). Shared by boot.js
// and the view; each bundle has its own copy.

/**
 * @typedef {object} EarlySocket  the socket boot.js opened, until the Connection takes it
 * @property {WebSocket} ws
 * @property {string} url
 * @property {string} token
 * @property {string} client  the hello's client id
 * @property {ArrayBuffer[]} messages  received so far, in order
 * @property {CloseEvent | null} closed  set if the socket closed before the takeover
 *
 * @typedef {object} EarlyWorker  the model worker boot.js started, until the Preparer takes it
 * @property {Worker} worker
 * @property {any[]} messages  what it sent so far, in order
 *
 * @typedef {object} Boot  `window.latticeBoot`; each part is taken (set to null) by its user
 * @property {EarlySocket | null} socket
 * @property {EarlyWorker | null} worker
 */

/** The token of the page's link (in the fragment, so the URL never sends it to the server). */
export function linkToken() {
  const params = new URLSearchParams(location.hash.slice(1));
  return params.get("token") ?? new URLSearchParams(location.search).get("token") ?? "";
}

/** The session socket's URL. */
export function socketUrl() {
  return `${location.protocol === "https:" ? "wss:" : "ws:"}//${location.host}/ws`;
}

/** A fresh client id: the hello's `client`, kept across reconnects (protocol section 3.1). */
export const clientId = () => `web-${Math.random().toString(36).slice(2, 10)}`;

/** The model worker's script, or null when the build names none (build.mjs defines it). */
export function workerUrl() {
  return typeof LATTICE_WORKER === "string" ? LATTICE_WORKER : null;
}

/** @returns {Boot} */
export function bootParts() {
  const page = /** @type {any} */ (globalThis);
  page.latticeBoot ??= { socket: null, worker: null };
  return page.latticeBoot;
}
