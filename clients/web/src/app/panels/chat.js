// Chat: the live session's messages with their time (also in a replay session: the audience
// talks while it watches) and the field to post one.

import { $, el, fill, wallClock } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function chatPanel(app) {
  $("chat-form").onsubmit = (/** @type {Event} */ e) => {
    e.preventDefault();
    const text = $("chat-text").value;
    if (text.trim()) app.api.chat(text).then(() => ($("chat-text").value = "")).catch(() => {});
  };
  return {
    update() {
      const chat = $("chat");
      const offset = app.conn.offset;
      fill(chat, /** @type {import("../scene.js").Scene} */ (app.scene).chat.map((m) => {
        const time = el("time", {}, wallClock(m.ts, offset));
        time.dateTime = new Date((m.ts - offset) * 1000).toISOString();
        return el("li", {}, time, el("b", {}, app.panels.nameOf(m.by)), `: ${m.text}`);
      }));
      chat.scrollTop = chat.scrollHeight;
    },
  };
}
