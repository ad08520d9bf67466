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
