// A replay session (docs/protocol.md section 13): the recording its meta names, downloaded once
// and read with recording.js, shown at the position of the live session's shared transport (or
// at the host's scrubber while it is dragged).

import { userMessage } from "./errors.js";
import { Player, readRecording, transportPosition } from "./recording.js";
import { segmentAt } from "./scene.js";
import { sha256Hex } from "./sha256.js";
import { toast } from "./ui.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Scene} Scene
 */

export class Replay {
  /**
   * @param {App} app
   * @param {Record<string, any>} meta the session's meta (meta.replay: the recording's sha256)
   */
  constructor(app, meta) {
    this.app = app;
    /** @type {string} */
    this.sha256 = meta.replay;
    this.name = String(meta.name ?? "");
    /** @type {Player | null} null until the recording is downloaded and read */
    this.player = null;
    /** s (meta.duration until the recording is read) */
    this.duration = Number(meta.duration) || 0;
    /** s, the transport's position at the last frame */
    this.position = 0;
    /** @type {number | null} s, the host's scrubber while dragging (not sent yet) */
    this.preview = null;
    /** @type {string | null} where a damaged recording stops */
    this.damage = null;
    /** @type {number | null} server time (s) the replayed scene last moved */
    this.changedAt = null;
  }

  /** Download the recording, check its sha256, read it and show its scene. */
  async load() {
    const got = await fetch(`/api/replays/${this.sha256}`, this.app.auth);
    if (!got.ok) throw new Error(`recording ${this.sha256.slice(0, 8)}: HTTP ${got.status}`);
    const data = new Uint8Array(await got.arrayBuffer());
    if (sha256Hex(data) !== this.sha256) throw new Error(`recording ${this.sha256.slice(0, 8)}: the download does not match its sha256`);
    const recording = readRecording(data);
    this.damage = recording.damage?.message ?? null;
    if (this.damage) toast(this.damage);
    this.player = await Player.open(recording);
    this.duration = this.player.duration;
    this.sync(true);
  }

  /**
   * Bring the replayed scene to the transport's position (or the host's scrubber preview) now;
   * when it moved, show its nodes, marks and panels.
   * @param {boolean} [force] show the scene even when it did not move
   */
  sync(force = false) {
    const app = this.app;
    const player = this.player;
    const live = app.conn.scene;
    if (!player || !live) return;
    this.position = this.preview ?? transportPosition(live.playback, app.conn.serverTime(), this.duration);
    const target = player.targetIndex(this.position);
    if (target === player.index && !force) return;
    player
      .moveTo(target)
      .then((changed) => {
        if (!changed && !force) return;
        this.changedAt = app.conn.serverTime();
        app.surfaces.show(player.scene);
        app.requestRefresh();
      })
      .catch((err) => toast(userMessage(err)));
  }

  /**
   * `latticeApp.state().replay` (docs/web-client.md).
   * @param {Scene | null} live
   * @param {number} t server time now (s)
   */
  describe(live, t) {
    return {
      sha256: this.sha256,
      name: this.name,
      loaded: this.player !== null,
      duration: this.duration,
      position: live ? transportPosition(live.playback, t, this.duration) : 0,
      playing: live ? segmentAt(live.playback, t)[0] : false,
      rate: live ? segmentAt(live.playback, t)[2] : 1,
      seq: this.player?.seq ?? null,
      ops: this.player?.nOps ?? null,
      hash: this.player?.sceneHash() ?? null,
      damage: this.damage,
      changedAt: this.changedAt,
    };
  }
}
