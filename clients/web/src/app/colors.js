// One colour per participant, the same on every page: pointers, incision lines, the people
// list. The colour follows the participant's place among the scene's participants sorted by
// id, which every page mirrors identically.

/** Distinct on the dark background and from the bone and skin colours. */
const PALETTE = [0x4cc9f0, 0xf72585, 0x80ed99, 0xffa62b, 0xb388eb, 0xff595e, 0x00bbf9, 0xfee440];

/**
 * @param {import("./scene.js").Scene | null} scene
 * @param {string} participant
 * @returns {number} 0xRRGGBB
 */
export function participantColor(scene, participant) {
  const ids = scene ? [...scene.participants.keys()].sort() : [];
  const index = ids.indexOf(participant);
  if (index >= 0) return PALETTE[index % PALETTE.length];
  let hash = 0;
  for (const c of participant) hash = (hash * 31 + c.charCodeAt(0)) >>> 0;
  return PALETTE[hash % PALETTE.length];
}

/** @param {number} color 0xRRGGBB */
export const cssColor = (color) => `#${color.toString(16).padStart(6, "0")}`;
