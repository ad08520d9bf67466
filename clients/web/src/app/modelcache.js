// Prepared models kept across page loads (IndexedDB), so that a warm reload does not round its
// models again: at most MAX_ENTRIES, each stamped with the build that made it (the worker's
// content-hashed file name), so a new build never reads an old layout. Models are patient data:
// they stay in this origin's storage until the site's data is cleared, as the HTTP cache keeps
// fetched ones. Every failure (no IndexedDB, a private window, a full disk) only means a miss.

const DB = "lattice-models";
const STORE = "prepared";
const MAX_ENTRIES = 64;

/**
 * @typedef {import("./prepare.js").PreparedModel} PreparedModel
 * @typedef {{sha: string, build: string, n: number, at: number, model: PreparedModel}} Entry
 */

/** @type {Promise<IDBDatabase | null> | null} */
let opened = null;

/** @returns {Promise<IDBDatabase | null>} */
function open() {
  opened ??= new Promise((resolve) => {
    try {
      const request = indexedDB.open(DB, 1);
      request.onupgradeneeded = () => request.result.createObjectStore(STORE, { keyPath: "sha" });
      request.onsuccess = () => resolve(request.result);
      request.onerror = () => resolve(null);
      request.onblocked = () => resolve(null);
    } catch {
      resolve(null);
    }
  });
  return opened;
}

/**
 * @template T
 * @param {"readonly" | "readwrite"} mode
 * @param {(store: IDBObjectStore) => IDBRequest<T>} use
 * @returns {Promise<T | null>}
 */
async function request(mode, use) {
  const db = await open();
  if (!db) return null;
  return new Promise((resolve) => {
    try {
      const r = use(db.transaction(STORE, mode).objectStore(STORE));
      r.onsuccess = () => resolve(r.result);
      r.onerror = () => resolve(null);
    } catch {
      resolve(null);
    }
  });
}

/**
 * The prepared model of `sha` at tessellation number n made by this build, or null.
 * @param {string} sha
 * @param {string} build
 * @param {number} n
 * @returns {Promise<PreparedModel | null>}
 */
export async function cached(sha, build, n) {
  /** @type {Entry | null} */
  const entry = await request("readonly", (store) => store.get(sha));
  return entry && entry.build === build && entry.n === n ? entry.model : null;
}

/**
 * Keep a prepared model (the store is emptied first when it holds MAX_ENTRIES).
 * @param {PreparedModel} model
 * @param {string} build
 */
export async function keep(model, build) {
  const count = await request("readonly", (store) => store.count());
  if (count !== null && count >= MAX_ENTRIES) await request("readwrite", (store) => store.clear());
  /** @type {Entry} */
  const entry = { sha: model.sha, build, n: model.first.n, at: Date.now(), model };
  await request("readwrite", (store) => store.put(entry));
}
