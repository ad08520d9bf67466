// People: who is online, each in their colour (that of their pointer and incision lines), with
// their role, whether they present (lead the view) or follow it, and whether they are speaking
// in chat (a message in the last 30 s). A host can hand the presenter role to someone, take it
// back (revoke: viewer again) and remove someone (two clicks). This page's own follow box is
// shown only where the role follows.

import { cssColor, participantColor } from "../colors.js";
import { $, el, fillIfChanged } from "../ui.js";

/** Seconds after a chat message during which its author counts as speaking. */
export const SPEAKING_S = 30;

/** @type {import("../panels.js").PanelFactory} */
export function peoplePanel(app) {
  $("follow").onchange = () => app.api.setFollow($("follow").checked);
  /** @type {string | null} the participant whose Remove awaits its confirmation */
  let removing = null;
  // "speaking" ends SPEAKING_S after a message, with no op to say so: the list alone is
  // redrawn then (a frame of the view costs seconds under software rendering).
  window.setInterval(() => {
    if ($("people").querySelector(".speaking")) update();
  }, 5000);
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
    /** @type {{pid: string, name: string, role: string, badges: string[], color: number, actions: string[]}[]} */
    const rows = [];
    for (const [pid, p] of scene.participants) {
      if (!p.online) continue;
      const leads = app.permissions.leads(p.role);
      const badges = [p.role];
      if (leads) badges.push("leads the view");
      else if (pid === app.me ? follow.on : follow.following.get(pid)) badges.push("following");
      if (now - (spoke.get(pid) ?? -Infinity) < SPEAKING_S) badges.push("speaking");
      const host = (/** @type {string} */ type) => app.editable && app.permissions.mayChange(app.role, type, { target: pid, me: app.me });
      const actions = [];
      if (host("role.grant") && p.role !== "presenter") actions.push("grant");
      if (host("role.revoke") && p.role === "presenter") actions.push("revoke");
      if (host("participant.kick")) actions.push(removing === pid ? "confirm" : "kick");
      rows.push({ pid, name: p.name + (pid === app.me ? " (you)" : ""), role: p.role, badges, color: participantColor(scene, pid), actions });
    }
    fillIfChanged($("people"), JSON.stringify(rows), () => rows.map((r) => {
      const swatch = el("span", { className: "swatch" });
      swatch.style.background = cssColor(r.color);
      const badges = r.badges.map((b) => el("span", { className: b === "speaking" ? "badge speaking" : "badge" }, b));
      const line = el("div", { className: "row" }, swatch, el("span", {}, r.name), ...badges);
      line.dataset.participant = r.pid;
      const name = /** @type {import("../scene.js").Participant} */ (scene.participants.get(r.pid)).name;
      for (const act of r.actions) {
        if (act === "grant") line.append(action(`Make ${name} the presenter`, "Make presenter", () => app.api.grant(r.pid, "presenter")));
        if (act === "revoke") line.append(action(`Take the presenter role back from ${name}`, "Take back", () => app.api.revoke(r.pid)));
        if (act === "kick") {
          line.append(action(`Remove ${name} from the session`, "Remove", () => {
            removing = r.pid;
            update();
            return Promise.resolve(0);
          }));
        }
        if (act === "confirm") {
          line.append(action(`Confirm: remove ${name} from the session`, "Confirm remove", () => {
            removing = null;
            return app.api.kick(r.pid);
          }));
        }
      }
      return el("li", {}, line);
    }));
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
