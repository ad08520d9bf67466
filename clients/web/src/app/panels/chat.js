// Chat: the live session's messages with their time (also in a replay session: the audience
// talks while it watches) and the field to post one.

import { $, el, fillIfChanged, wallClock } from "../ui.js";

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
      const messages = /** @type {import("../scene.js").Scene} */ (app.scene).chat.map((m) => ({
        name: app.panels.nameOf(m.by), text: m.text, time: wallClock(m.ts, offset), at: (m.ts - offset) * 1000,
      }));
      const before = chat.childElementCount;
      fillIfChanged(chat, JSON.stringify(messages.map((m) => [m.name, m.text, m.time])), () => messages.map((m) => {
        const time = el("time", {}, m.time);
        time.dateTime = new Date(m.at).toISOString();
        return el("li", {}, time, el("b", {}, m.name), `: ${m.text}`);
      }));
      if (chat.childElementCount !== before) chat.scrollTop = chat.scrollHeight;
    },
  };
}
