// Who this page joins as: what the link's token says about itself (read, not trusted: the
// server checks it), the display name a guest gives when the link has none (asked once, kept
// in localStorage per session), and the guest key of a reusable link (docs/protocol.md
// section 11), kept in sessionStorage so that a reload of the tab is the same person while
// another tab is another one. DOM-free but for the name dialog, and import-free: boot.js, which
// sends the first hello before the view loads, bundles it.

/**
 * @typedef {object} LinkClaims  the token's payload as the page reads it (unverified)
 * @property {string} session
 * @property {string} role
 * @property {string} name  empty: the guest names itself
 * @property {boolean} reusable
 * @property {number} expires  unix seconds
 */

/**
 * The payload of a join token, or null when it cannot be read (the server then says why).
 * @param {string} token
 * @returns {LinkClaims | null}
 */
export function readClaims(token) {
  try {
    const body = token.split(".")[0].replace(/-/g, "+").replace(/_/g, "/");
    const data = JSON.parse(new TextDecoder().decode(Uint8Array.from(atob(body), (c) => c.charCodeAt(0))));
    if (typeof data !== "object" || data === null) return null;
    return {
      session: String(data.s ?? ""),
      role: String(data.r ?? ""),
      name: typeof data.n === "string" ? data.n : "",
      reusable: data.m === true,
      expires: Number(data.exp),
    };
  } catch {
    return null;
  }
}

/** @param {Storage} store @param {string} key */
function read(store, key) {
  try {
    return store.getItem(key);
  } catch {
    return null; // storage disabled: nothing is remembered
  }
}

/** @param {Storage} store @param {string} key @param {string} value */
function write(store, key, value) {
  try {
    store.setItem(key, value);
  } catch {
    // storage disabled or full: the page still works, it just asks again next time
  }
}

/**
 * The guest key of a reusable link: random, kept per tab and token; never sent to anyone but
 * the server (hello `guest`).
 * @param {string} token
 */
export function guestKey(token) {
  const slot = `lattice.guest.${token.slice(-16)}`;
  let key = read(sessionStorage, slot);
  if (!key || !/^[0-9a-f]{32}$/.test(key)) {
    const bytes = crypto.getRandomValues(new Uint8Array(16));
    key = [...bytes].map((b) => b.toString(16).padStart(2, "0")).join("");
    write(sessionStorage, slot, key);
  }
  return key;
}

/** @param {string} session */
const nameSlot = (session) => `lattice.name.${session}`;

/**
 * The hello's further fields for this link (`guest` for a reusable one, the `name` a guest
 * gave for one without a name), or null while that name is still to be asked.
 * @param {string} token
 * @returns {Record<string, string> | null}
 */
export function joinFields(token) {
  const claims = readClaims(token);
  /** @type {Record<string, string>} */
  const fields = {};
  if (claims?.reusable) fields.guest = guestKey(token);
  if (claims && claims.name === "") {
    const name = read(localStorage, nameSlot(claims.session))?.trim();
    if (!name) return null;
    fields.name = name;
  }
  return fields;
}

/**
 * Ask the guest's name in the join dialog and keep it for the session. Resolves once given.
 * @param {string} token
 * @returns {Promise<void>}
 */
export function askName(token) {
  const claims = readClaims(token);
  const dialog = /** @type {HTMLElement} */ (document.getElementById("join"));
  const field = /** @type {HTMLInputElement} */ (document.getElementById("join-name"));
  const form = /** @type {HTMLFormElement} */ (document.getElementById("join-form"));
  dialog.hidden = false;
  field.focus();
  return new Promise((resolve) => {
    form.onsubmit = (e) => {
      e.preventDefault();
      const name = field.value.trim().slice(0, 200);
      if (!name) return;
      write(localStorage, nameSlot(claims?.session ?? ""), name);
      dialog.hidden = true;
      resolve();
    };
  });
}
