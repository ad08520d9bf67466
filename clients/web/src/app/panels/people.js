// People: who is online, each in their colour (that of their pointer and incision lines), with
// their role, whether they present (lead the view) or follow it, and whether they are speaking
// in chat (a message in the last 30 s). A host can hand the presenter role to someone, take it
// back (revoke: viewer again) and remove someone (two clicks). This page's own follow box is
// shown only where the role follows.

import { cssColor, participantColor } from "../colors.js";
import { $, el, fill } from "../ui.js";

/** Seconds after a chat message during which its author counts as speaking. */
export const SPEAKING_S = 30;

/** @type {import("../panels.js").PanelFactory} */
export function peoplePanel(app) {
  $("follow").onchange = () => app.api.setFollow($("follow").checked);
  /** @type {string | null} the participant whose Remove awaits its confirmation */
  let removing = null;
  const update = () => {
    const scene = /** @type {import("../scene.js").Scene} */ (app.scene);
    const follow = app.follow;
    $("follow-row").hidden = follow.leads;
    $("follow").checked = follow.on;
    const leader = follow.leader();
    $("leader").textContent = follow.leads ? "You lead the view." : leader ? `Presenter: ${app.panels.nameOf(leader)}` : "";
    const now = app.conn.serverTime();
    /** @type {Map<string, number>} participant -> time of their last message */
    const spoke = new Map();
    for (const m of scene.chat) spoke.set(m.by, m.ts);
    const items = [];
    for (const [pid, p] of scene.participants) {
      if (!p.online) continue;
      const leads = app.permissions.leads(p.role);
      const badges = [el("span", { className: "badge" }, p.role)];
      if (leads) badges.push(el("span", { className: "badge" }, "leads the view"));
      else if (pid === app.me ? follow.on : follow.following.get(pid)) badges.push(el("span", { className: "badge" }, "following"));
      if (now - (spoke.get(pid) ?? -Infinity) < SPEAKING_S) badges.push(el("span", { className: "badge speaking" }, "speaking"));
      const swatch = el("span", { className: "swatch" });
      swatch.style.background = cssColor(participantColor(scene, pid));
      const row = el("div", { className: "row" }, swatch, el("span", {}, p.name + (pid === app.me ? " (you)" : "")), ...badges);
      row.dataset.participant = pid;
      const host = (/** @type {string} */ type) => app.editable && app.permissions.mayChange(app.role, type, { target: pid, me: app.me });
      if (host("role.grant") && p.role !== "presenter") {
        row.append(action(`Make ${p.name} the presenter`, "Make presenter", () => app.api.grant(pid, "presenter")));
      }
      if (host("role.revoke") && p.role === "presenter") {
        row.append(action(`Take the presenter role back from ${p.name}`, "Take back", () => app.api.revoke(pid)));
      }
      if (host("participant.kick")) {
        const confirm = removing === pid;
        row.append(action(`Remove ${p.name} from the session`, confirm ? "Confirm remove" : "Remove", () => {
          if (!confirm) {
            removing = pid;
            update();
            return Promise.resolve(0);
          }
          removing = null;
          return app.api.kick(pid);
        }));
      }
      items.push(el("li", {}, row));
    }
    fill($("people"), items);
  };
  return { update };
}

/**
 * @param {string} label accessible name
 * @param {string} text
 * @param {() => Promise<unknown>} run
 */
function action(label, text, run) {
  const button = el("button", { type: "button", textContent: text });
  button.setAttribute("aria-label", label);
  button.onclick = () => run().catch(() => {});
  return button;
}
