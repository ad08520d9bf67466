// What a role may do, as far as the page needs to know it: which controls to enable, and whose
// ephemeral frames (camera, follow) to act on. The server decides; it refuses the rest.

/** Roles that may edit content (opacity, visibility, transforms, pins, incisions). */
const CONTENT = new Set(["host", "presenter", "editor", "bot"]);
/** Roles that may drive playback and stage the view (camera, follow). */
const STAGE = new Set(["host", "presenter", "bot"]);

/** @param {string | null | undefined} role */
export const mayEdit = (role) => CONTENT.has(role ?? "");

/** @param {string | null | undefined} role */
export const mayStage = (role) => STAGE.has(role ?? "");
