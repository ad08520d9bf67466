// What a role may do, as far as the page needs to know it: which controls to enable, and whose
// camera to follow. The server's welcome carries its table (`permissions`: {ops: {type:
// [roles]}, eph: {kind: [roles]}, own_only: {type: [roles]}}); the page keeps no copy of its
// own except the fallback below, used only before the first welcome. The server decides
// either way: it refuses what a role may not do.

const CONTENT = ["bot", "editor", "host", "presenter"];
const STAGE = ["bot", "host", "presenter"];
const FALLBACK = {
  ops: Object.fromEntries([
    ...["node.transform", "node.opacity", "node.visibility", "annotation.add", "incision.add"].map((t) => [t, CONTENT]),
    ...["playback.play", "playback.pause", "playback.seek", "playback.rate"].map((t) => [t, STAGE]),
    ["chat.post", [...CONTENT, "viewer"]],
  ]),
  eph: { camera: STAGE, follow: STAGE, drag: CONTENT, pointer: [...CONTENT, "viewer"] },
  own_only: {},
};

/**
 * @param {unknown} table
 * @returns {Record<string, string[]>}
 */
const rolesBy = (table) => (table && typeof table === "object" ? /** @type {Record<string, string[]>} */ (table) : {});

export class Permissions {
  /** @param {any} [table] a welcome's `permissions` (the fallback when absent) */
  constructor(table) {
    const source = table && typeof table === "object" ? table : FALLBACK;
    this.ops = rolesBy(source.ops);
    this.eph = rolesBy(source.eph);
    this.ownOnly = rolesBy(source.own_only);
  }

  /**
   * Whether `role` may send ops of `type` (on what it authored only, if ownOnly names it).
   * @param {string | null | undefined} role
   * @param {string} type
   */
  mayApply(role, type) {
    const roles = this.ops[type];
    return typeof role === "string" && Array.isArray(roles) && roles.includes(role);
  }

  /**
   * Whether `role` may send ephemeral frames of `kind`.
   * @param {string | null | undefined} role
   * @param {string} kind
   */
  maySend(role, kind) {
    const roles = this.eph[kind];
    return typeof role === "string" && Array.isArray(roles) && roles.includes(role);
  }

  /**
   * Whether `role` leads the view (it may ask the others to follow it): a page streams its
   * camera when it leads, and follows the camera of those who lead.
   * @param {string | null | undefined} role
   */
  leads(role) {
    return this.maySend(role, "follow");
  }
}
