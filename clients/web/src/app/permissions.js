// What a role may do, as far as the page needs to know it: which controls to enable, and whose
// camera to follow. The server's welcome carries its table (`permissions`: {ops: {type:
// [roles]}, eph: {kind: [roles]}, own_only: {type: [roles]}, not_on_self: [type]}); the page
// keeps no copy of its own: before the first welcome nothing is allowed. The server decides
// either way: it refuses what a role may not do.

/**
 * @param {unknown} table
 * @returns {Record<string, string[]>}
 */
const rolesBy = (table) => (table && typeof table === "object" ? /** @type {Record<string, string[]>} */ (table) : {});

export class Permissions {
  /** @param {any} [table] a welcome's `permissions` (nothing allowed when absent) */
  constructor(table) {
    const source = table && typeof table === "object" ? table : {};
    this.ops = rolesBy(source.ops);
    this.eph = rolesBy(source.eph);
    this.ownOnly = rolesBy(source.own_only);
    /** @type {string[]} */
    this.notOnSelf = Array.isArray(source.not_on_self) ? source.not_on_self : [];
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
   * Whether `role` may send an op of `type` on something `author` made (own-only rules), or
   * on `target` participant (never yourself where the table says so).
   * @param {string | null | undefined} role
   * @param {string} type
   * @param {{author?: string | null, target?: string | null, me?: string | null}} what
   */
  mayChange(role, type, { author = null, target = null, me = null }) {
    if (!this.mayApply(role, type)) return false;
    const own = this.ownOnly[type];
    if (Array.isArray(own) && own.includes(/** @type {string} */ (role)) && author !== null && author !== me) return false;
    return !(this.notOnSelf.includes(type) && target !== null && target === me);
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
