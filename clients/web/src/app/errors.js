// Every failure a user can see is worded here, in one place.

/** @type {Record<string, string>} */
const MESSAGES = {
  forbidden: "Your role does not allow this change.",
  kicked: "A host removed you from this session.",
  bad_token: "This join link is not valid. Ask the host for a new one.",
  no_link: "This page needs a join link (…/join#token=…). Ask the host for one.",
  protocol: "This page and the server do not understand each other. Reload the page.",
  forged: "This join link is not valid. Ask the host for a new one.",
  expired: "This join link has expired. Ask the host for a new one.",
  no_session: "This session does not exist (any more).",
  unavailable: "The server is restarting; your change will be sent again.",
  rate_limited: "Too many changes at once; some were dropped.",
  not_found: "That item is no longer in the scene.",
  closed: "The connection is closed.",
  disconnected: "Not connected: your change was not sent.",
  busy: "Too many changes are waiting for the server.",
  model: "A model could not be loaded.",
};

/**
 * A message for the user from an error code (protocol section 9) or a thrown error.
 * @param {unknown} error an Error with an optional `code`, or a code string
 */
export function userMessage(error) {
  const code = typeof error === "string" ? error : /** @type {any} */ (error)?.code;
  if (code && MESSAGES[code]) return MESSAGES[code];
  const text = error instanceof Error ? error.message : String(error);
  return `Something went wrong: ${text}`;
}
