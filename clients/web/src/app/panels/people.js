// People: who is online with their role, and following the presenter's camera.

import { $, el, fill } from "../ui.js";

/** @type {import("../panels.js").PanelFactory} */
export function peoplePanel(app) {
  $("follow").onchange = () => (app.state.follow = $("follow").checked);
  return {
    update() {
      const people = /** @type {import("../scene.js").Scene} */ (app.scene).participants;
      fill($("people"), [...people.values()].filter((p) => p.online).map((p) =>
        el("li", {}, p.name, el("span", { className: "muted" }, ` ${p.role}`))));
    },
  };
}
