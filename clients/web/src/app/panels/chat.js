// Chat: the live session's messages (also in a replay session: the audience talks while it
// watches) and the field to post one.

import { $, el, fill } from "../ui.js";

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
      fill(chat, /** @type {import("../scene.js").Scene} */ (app.scene).chat.map((m) =>
        el("li", {}, el("b", {}, app.panels.nameOf(m.by)), `: ${m.text}`)));
      chat.scrollTop = chat.scrollHeight;
    },
  };
}
