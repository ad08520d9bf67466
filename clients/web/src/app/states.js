// The page's connection as the user sees it. The status badge says live, syncing, connecting
// or reconnecting; edits are enabled only while the page is live and synced (after a drop they
// stay disabled until the reconnected page has the server's state again). A link that cannot
// join (none, malformed, forged, expired, for a session that is gone, or a participant who was
// removed) shows its message and no controls at all.

import { userMessage } from "./errors.js";
import { $, toast } from "./ui.js";

/** @typedef {import("./conference.js").App} App */

/** Close codes after which the page cannot join with this link, and what they mean when the
 * server's error frame did not say (docs/protocol.md section 9). */
const FATAL = { 4001: "bad_token", 4003: "kicked", 4004: "no_session", 4002: "protocol", 1009: "protocol" };

/** Error codes of a refused hello that end the page (the link will not work again). */
const LINK_ERRORS = new Set(["bad_token", "forged", "expired", "no_session", "kicked", "forbidden"]);

const BADGE = { connecting: "connecting…", live: "live", syncing: "syncing…", reconnecting: "reconnecting…", closed: "disconnected" };

export class LinkState {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {string | null} the last error the server sent outside an op (a refused hello) */
    this.lastError = null;
    /** @type {string | null} set once the link is known not to work: the page is over */
    this.fatal = null;
  }

  /**
   * @param {string} status
   * @param {string} detail
   */
  status(status, detail) {
    const app = this.app;
    app.status = status;
    if (status === "live") this.lastError = null;
    if (status === "closed" && !app.leaving) {
      const code = Number.parseInt(detail, 10);
      const reason = this.lastError ?? /** @type {Record<number, string>} */ (FATAL)[code] ?? null;
      if (reason) this.end(reason);
      else toast(userMessage("closed"));
    }
    this.badge();
    app.requestRefresh();
  }

  /**
   * An error not tied to an op.
   * @param {string} code
   * @param {string} message
   */
  error(code, message) {
    if (LINK_ERRORS.has(code)) this.lastError = code === "forbidden" ? "kicked" : code;
    else toast(userMessage({ code, message }));
  }

  /** The badge: what the connection is doing, in words. */
  badge() {
    const app = this.app;
    // (The connection reports "connecting" from its constructor, before app.conn is set.)
    const state = app.status === "live" && !app.conn?.synced ? "syncing" : app.status;
    const badge = $("status");
    badge.dataset.state = state;
    badge.textContent = /** @type {Record<string, string>} */ (BADGE)[state] ?? state;
  }

  /**
   * The link cannot join: its message, and nothing else on the page.
   * @param {string} code an error code of errors.js
   */
  end(code) {
    this.fatal = code;
    $("fatal-title").textContent = "This link cannot join the session";
    $("fatal-message").textContent = userMessage(code);
    $("fatal").hidden = false;
    document.querySelector("main")?.setAttribute("hidden", "");
    for (const node of document.querySelectorAll("header button, header #me")) /** @type {HTMLElement} */ (node).hidden = true;
    $("join").hidden = true;
  }
}
