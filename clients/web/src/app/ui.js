// DOM panels of the conference view. User text (names, annotations, chat) only ever goes in
// through textContent: nothing from the network is parsed as HTML.

/**
 * @param {string} id
 * @returns {any}
 */
export const $ = (id) => document.getElementById(id);

/**
 * Element with text children (strings become text nodes) and properties.
 * @param {string} tag
 * @param {Record<string, any>} [props]
 * @param {(Node | string)[]} children
 */
export function el(tag, props = {}, ...children) {
  const node = Object.assign(document.createElement(tag), props);
  for (const child of children) node.append(typeof child === "string" ? document.createTextNode(child) : child);
  return node;
}

/**
 * Replace a list's items.
 * @param {HTMLElement} list
 * @param {Node[]} items
 */
export function fill(list, items) {
  list.replaceChildren(...items);
}

/** @type {WeakMap<HTMLElement, string>} what each list shows now */
const shownKeys = new WeakMap();

/**
 * Replace a list's items only when what it shows changed (`key`): a list redrawn on every
 * update would swallow clicks (an element replaced between press and release gets none).
 * @param {HTMLElement} list
 * @param {string} key
 * @param {() => Node[]} items
 */
export function fillIfChanged(list, key, items) {
  if (shownKeys.get(list) === key) return;
  shownKeys.set(list, key);
  list.replaceChildren(...items());
}

let toastTimer = 0;

/** @param {string} message */
export function toast(message) {
  const box = $("toast");
  box.textContent = message;
  box.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = window.setTimeout(() => (box.hidden = true), 4000);
}

/**
 * Enable the controls whose op (attribute data-op) `may` allows, disable the others.
 * @param {(op: string, control: HTMLElement) => boolean} may
 */
export function enableControls(may) {
  for (const node of document.querySelectorAll("[data-op]")) {
    const control = /** @type {HTMLInputElement} */ (node);
    control.disabled = !may(/** @type {string} */ (control.dataset.op), control);
  }
}

/**
 * A server time (s) as the local wall-clock time HH:MM.
 * @param {number} serverSeconds
 * @param {number} offset server - local clock (s)
 */
export function wallClock(serverSeconds, offset) {
  const d = new Date((serverSeconds - offset) * 1000);
  return `${String(d.getHours()).padStart(2, "0")}:${String(d.getMinutes()).padStart(2, "0")}`;
}

/**
 * Seconds as m:ss.s
 * @param {number} t
 */
export function clock(t) {
  const m = Math.floor(t / 60);
  return `${m}:${(t - 60 * m).toFixed(1).padStart(4, "0")}`;
}

/**
 * Throttle: run at most every `ms` milliseconds, trailing call kept.
 * @param {number} ms
 * @param {() => void} fn
 */
export function throttle(ms, fn) {
  let last = 0;
  let timer = 0;
  return () => {
    const wait = last + ms - Date.now();
    if (wait <= 0) {
      last = Date.now();
      fn();
    } else if (!timer) {
      timer = window.setTimeout(() => {
        timer = 0;
        last = Date.now();
        fn();
      }, wait);
    }
  };
}
