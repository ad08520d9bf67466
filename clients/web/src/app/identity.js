// Who this page joins as: what the link's token says about itself (read, not trusted: the
// server checks it), the display name a guest gives when the link has none (asked once, kept
// in localStorage per session), and the guest key of a reusable link (docs/protocol.md
// section 11), kept in sessionStorage so that a reload of the tab is the same person while
// another tab is another one.

import { $ } from "./ui.js";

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
  if (!key || !/^[A-Za-z0-9]{16,64}$/.test(key)) {
    const bytes = crypto.getRandomValues(new Uint8Array(16));
    key = [...bytes].map((b) => b.toString(16).padStart(2, "0")).join("");
    write(sessionStorage, slot, key);
  }
  return key;
}

/**
 * The display name to join with when the link has none: the one given before in this session,
 * else asked in the join dialog. Resolves with the name (never empty).
 * @param {LinkClaims} claims
 * @returns {Promise<string>}
 */
export function askName(claims) {
  const slot = `lattice.name.${claims.session}`;
  const known = read(localStorage, slot);
  if (known && known.trim()) return Promise.resolve(known.trim());
  const dialog = $("join");
  const field = $("join-name");
  dialog.hidden = false;
  field.focus();
  return new Promise((resolve) => {
    $("join-form").onsubmit = (/** @type {Event} */ e) => {
      e.preventDefault();
      const name = String(field.value).trim().slice(0, 200);
      if (!name) return;
      write(localStorage, slot, name);
      dialog.hidden = true;
      resolve(name);
    };
  });
}
