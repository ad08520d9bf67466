// The session connection (docs/protocol.md): hello/welcome, snapshot or resumed tail, the
// models sent inline after the first snapshot, ops and acks with exactly-once resends, the
// ephemeral lane, clock sync and automatic reconnect with full-jitter exponential backoff. It
// keeps the scene mirror and tells its owner what changed. Its first socket is the one boot.js
// opened while the page loaded, when there is one.

import { decode, encode } from "@msgpack/msgpack";

import { bootParts, clientId } from "./link.js";
import { applyOp, sceneFromWire } from "./scene.js";

/** Close codes after which reconnecting cannot help (protocol section 9), until the welcome
 * names the server's own (`fatal_close_codes`). */
const FINAL_CLOSES = [1000, 1009, 4001, 4002, 4003, 4004];
const BACKOFF_BASE = 0.25;
const BACKOFF_CAP = 10;
const MAX_UNACKED = 512;
/** How long after the snapshot the models frame may take before the models are fetched (a
 * server that ignores `inline_models` sends none; ops may come before it). */
const INLINE_WAIT_MS = 3000;

/**
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {"connecting" | "live" | "reconnecting" | "closed"} Status
 * @typedef {object} Listener
 * @property {(scene: Scene, changed: any[] | null) => void} scene  after a snapshot (changed
 *   null) or after records were applied
 * @property {(frame: any) => void} eph
 * @property {(status: Status, detail: string) => void} status
 * @property {(code: string, message: string) => void} error  errors not tied to an op
 *
 * @typedef {import("./link.js").EarlySocket} EarlySocket
 */

/**
 * The socket boot.js opened for this url and token, once (null if there is none, or if it is
 * for another link).
 * @param {string} url
 * @param {string} token
 * @returns {EarlySocket | null}
 */
function takeEarlySocket(url, token) {
  const parts = bootParts();
  const early = parts.socket;
  parts.socket = null;
  if (!early || early.url !== url || early.token !== token) {
    early?.ws.close(1000);
    return null;
  }
  return early;
}

/** A refused op or a lost connection, with the protocol's error code. */
export class OpError extends Error {
  /**
   * @param {string} code
   * @param {string} message
   */
  constructor(code, message) {
    super(message);
    this.name = "OpError";
    this.code = code;
  }
}

export class Connection {
  /**
   * @param {string} url ws:// or wss:// URL of /ws
   * @param {string} token
   * @param {Listener} listener
   * @param {{hello?: Record<string, string>, start?: boolean}} [options] `hello`: further
   *   fields of every hello (`name`, `guest`: docs/protocol.md section 3.1); `start: false`
   *   waits for open() (the page first asks the guest's name)
   */
  constructor(url, token, listener, options = {}) {
    this.url = url;
    this.token = token;
    this.listener = listener;
    this.hello = options.hello ?? {};
    this.client = clientId();
    /** @type {Scene | null} */
    this.scene = null;
    this.epoch = -1;
    this.seq = 0;
    this.head = 0;
    /** @type {any} */
    this.welcome = null;
    this.cseq = 0;
    /** @type {Map<number, {op: any, resolve: (seq: number) => void, reject: (e: Error) => void}>} */
    this.pending = new Map();
    this.offset = 0;
    this.bestRtt = Infinity;
    this.attempt = 0;
    this.closed = false;
    /** @type {WebSocket | null} */
    this.ws = null;
    /** @type {ReturnType<typeof setTimeout> | undefined} */
    this.timer = undefined;
    /** @type {Set<number>} */
    this.fatal = new Set(FINAL_CLOSES);
    /** @type {Map<string, Uint8Array>} models the server sent inline, until they are taken */
    this.inlined = new Map();
    /** Settles when the models frame this connection asked for has arrived (or cannot). */
    this.inlineSettled = Promise.resolve();
    /** @type {() => void} */
    this.settleInline = () => {};
    if (options.start !== false) this.open();
  }

  /**
   * A model's .lat bytes if the server sent them inline: waits for the models frame when one is
   * due; null when the model was not among them (fetch it). Each is handed out once.
   * @param {string} sha
   * @returns {Promise<Uint8Array | null>}
   */
  async inlineModel(sha) {
    await this.inlineSettled;
    const data = this.inlined.get(sha) ?? null;
    this.inlined.delete(sha);
    return data;
  }

  /** The next hello asks for the models inline (the first one only: later we have them). */
  expectInline() {
    this.settleInline();
    this.inlineSettled = new Promise((resolve) => (this.settleInline = () => resolve(undefined)));
  }

  /** Server time now (s), from the best clock-sync sample. */
  serverTime() {
    return Date.now() / 1000 + this.offset;
  }

  /** Whether the mirror has every record up to the welcome's head. */
  get synced() {
    return this.scene !== null && this.seq >= this.head;
  }

  open() {
    this.listener.status(this.attempt ? "reconnecting" : "connecting", "");
    const early = this.attempt === 0 && !this.scene ? takeEarlySocket(this.url, this.token) : null;
    if (early) {
      this.adopt(early);
      return;
    }
    const ws = new WebSocket(this.url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    const inline = !this.scene;
    if (inline) this.expectInline();
    ws.onopen = () => {
      const resume = this.scene ? [this.epoch, this.seq] : null;
      this.send({ t: "hello", v: 1, token: this.token, client: this.client, resume, inline_models: inline, ...this.hello });
    };
    this.listen(ws);
  }

  /** @param {WebSocket} ws */
  listen(ws) {
    ws.onmessage = (event) => {
      if (!(event.data instanceof ArrayBuffer)) return;
      this.receive(decode(new Uint8Array(event.data)));
    };
    ws.onclose = (event) => this.lost(event.code, event.reason);
  }

  /**
   * Take over boot.js's socket: its hello (with inline models) is sent or about to be; what it
   * received so far is handled after the owner's constructor has returned, then the rest as it
   * comes.
   * @param {EarlySocket} early
   */
  adopt(early) {
    this.client = early.client;
    this.ws = early.ws;
    this.expectInline();
    queueMicrotask(() => {
      for (const data of early.messages.splice(0)) {
        try {
          this.receive(decode(new Uint8Array(data)));
        } catch (err) {
          reportError(err); // as a throwing onmessage would, without losing the rest
        }
      }
      if (early.closed) this.lost(early.closed.code, early.closed.reason);
      else this.listen(early.ws);
    });
  }

  /** @param {any} frame */
  send(frame) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(encode(frame));
  }

  /** @param {any} f */
  receive(f) {
    switch (f.t) {
      case "welcome":
        this.welcome = f;
        if (Array.isArray(f.fatal_close_codes)) this.fatal = new Set(f.fatal_close_codes);
        this.head = f.head;
        this.attempt = 0;
        if (f.mode === "snapshot") this.seq = 0;
        this.listener.status("live", "");
        this.syncClock();
        // Resend every unacked op with its original cseq: the server answers dup acks for the
        // ones it already applied (exactly once).
        for (const [cseq, entry] of this.pending) this.send({ t: "op", cseq, op: entry.op });
        break;
      case "snapshot":
        setTimeout(this.settleInline, INLINE_WAIT_MS);
        this.scene = sceneFromWire(f.scene);
        this.epoch = f.epoch;
        this.seq = f.seq;
        this.listener.scene(this.scene, null);
        break;
      case "models":
        for (const entry of Array.isArray(f.models) ? f.models : []) {
          if (typeof entry?.sha256 === "string" && entry.data instanceof Uint8Array) this.inlined.set(entry.sha256, entry.data);
        }
        this.settleInline();
        break;
      case "ops": {
        if (!this.scene) return;
        const applied = [];
        for (const record of f.ops) {
          if (record.seq <= this.seq) continue;
          if (record.seq !== this.seq + 1) {
            this.send({ t: "resync" }); // a gap: never guess
            break;
          }
          try {
            applyOp(this.scene, record);
          } catch {
            this.send({ t: "resync" });
            break;
          }
          this.seq = record.seq;
          applied.push(record);
        }
        if (applied.length) this.listener.scene(this.scene, applied);
        break;
      }
      case "ack": {
        const entry = this.pending.get(f.cseq);
        this.pending.delete(f.cseq);
        entry?.resolve(f.seq);
        break;
      }
      case "error": {
        const entry = f.cseq !== undefined ? this.pending.get(f.cseq) : undefined;
        if (entry) {
          this.pending.delete(f.cseq);
          entry.reject(new OpError(f.code, f.message));
        } else this.listener.error(f.code, f.message);
        break;
      }
      case "eph":
        this.listener.eph(f);
        break;
      case "pong": {
        const now = Date.now() / 1000;
        const rtt = now - f.ct;
        if (f.ct !== null && rtt <= this.bestRtt) {
          this.bestRtt = rtt;
          this.offset = f.st - (f.ct + rtt / 2);
        }
        break;
      }
    }
  }

  /** Eight pings; each pong's sample is kept when its round trip is the shortest so far. */
  syncClock() {
    this.bestRtt = Infinity;
    for (let k = 0; k < 8; k++) {
      setTimeout(() => this.send({ t: "ping", id: k, ct: Date.now() / 1000 }), 40 * k);
    }
  }

  /**
   * Submit a durable op; resolves with its seq once it is durable (and applied here).
   * @param {any} op
   * @returns {Promise<number>}
   */
  submit(op) {
    if (this.pending.size >= MAX_UNACKED) {
      return Promise.reject(new OpError("busy", "too many changes are waiting for the server"));
    }
    const cseq = ++this.cseq;
    return new Promise((resolve, reject) => {
      this.pending.set(cseq, { op, resolve, reject });
      this.send({ t: "op", cseq, op });
    });
  }

  /** @param {any} payload an ephemeral frame without `t` */
  ephemeral(payload) {
    if (this.welcome && this.ws?.readyState === WebSocket.OPEN) this.send({ t: "eph", ...payload });
  }

  /**
   * @param {number} code
   * @param {string} reason
   */
  lost(code, reason) {
    this.ws = null;
    this.settleInline(); // no models frame on this connection any more: fetch them
    if (this.closed || this.fatal.has(code)) {
      this.closed = true;
      for (const entry of this.pending.values()) entry.reject(new OpError("closed", reason || `closed (${code})`));
      this.pending.clear();
      this.listener.status("closed", `${code}${reason ? ": " + reason : ""}`);
      return;
    }
    const delay = Math.random() * Math.min(BACKOFF_CAP, BACKOFF_BASE * 2 ** this.attempt);
    this.attempt += 1;
    this.listener.status("reconnecting", `in ${delay.toFixed(1)} s`);
    this.timer = setTimeout(() => this.open(), delay * 1000);
  }

  /** Leave the session (bye); no reconnect. */
  close() {
    this.closed = true;
    clearTimeout(this.timer);
    this.send({ t: "bye" });
    this.ws?.close(1000);
  }
}
