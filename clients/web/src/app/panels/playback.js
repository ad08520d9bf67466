// Playback: play and pause, the timeline (a replay's scrubber in a replay session) and the rate.

import { clock, $ } from "../ui.js";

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
  $("rate").onchange = () => app.api.setRate(Number($("rate").value)).catch(() => {});
  return {
    frame() {
      const { position, duration } = app.timeline();
      $("time").textContent = `${clock(position)} / ${clock(duration)}`;
      seek.max = String(duration || 1);
      if (document.activeElement !== seek && app.replay?.preview == null) seek.value = String(position);
      $("play").textContent = app.scene?.playback.current[0] ? "Pause" : "Play";
    },
  };
}
