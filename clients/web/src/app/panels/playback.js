// Playback: play and pause, the timeline (a replay's scrubber in a replay session) and the
// speed. Every control shows the committed shared state (the scene's playback), not what this
// page last chose: a speed set by someone else, or before a reload, is the one shown.

import { $, clock, el } from "../ui.js";

/**
 * The committed speed: the newest playback segment's rate (the one in effect, or about to be).
 * @param {import("../conference.js").App} app
 */
export function committedRate(app) {
  return app.scene?.playback.current[2] ?? 1;
}

/** @param {number} rate */
const rateText = (rate) => `${Number(rate.toFixed(4))}x`;

/** @type {import("../panels.js").PanelFactory} */
export function playbackPanel(app) {
  /** Play or pause; a replay plays once (from the start when it is at its end). */
  const togglePlay = async () => {
    if (app.scene?.playback.current[0]) return app.api.pause();
    const replay = app.replay;
    if (!replay) return app.api.play({ loop: true });
    if (replay.position >= replay.duration) await app.api.seek(0);
    return app.api.play();
  };
  const seek = $("seek");
  const rate = $("rate");
  $("play").onclick = () => togglePlay().catch(() => {});
  // A replay's scrubber previews locally while dragged and sends one seek on release.
  seek.oninput = () => {
    if (!app.replay) return;
    app.replay.preview = Number(seek.value);
    app.updateMatrices();
  };
  seek.onchange = () => {
    const replay = app.replay;
    app.api.seek(Number(seek.value)).catch(() => {}).finally(() => {
      if (replay) replay.preview = null;
      app.updateMatrices();
    });
  };
  // Until the op lands the menu shows the choice; a refusal puts the committed speed back.
  rate.onchange = () => app.api.setRate(Number(rate.value)).catch(() => showRate());
  const showRate = () => {
    const value = committedRate(app);
    const key = String(value);
    if (![...rate.options].some((o) => o.value === key)) {
      // A speed the menu does not offer (set by a script or a bot): shown as an entry of its own.
      const option = el("option", { value: key, textContent: rateText(value) });
      const after = [...rate.options].find((o) => Number(o.value) > value);
      rate.insertBefore(option, after ?? null);
    }
    rate.value = key;
  };
  return {
    update: showRate,
    frame() {
      const { position, duration } = app.timeline();
      $("time").textContent = `${clock(position)} / ${clock(duration)} at ${rateText(committedRate(app))}`;
      seek.max = String(duration || 1);
      if (document.activeElement !== seek && app.replay?.preview == null) seek.value = String(position);
      $("play").textContent = app.scene?.playback.current[0] ? "Pause" : "Play";
    },
  };
}
