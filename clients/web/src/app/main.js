// The conference view's entry point: joins the session named by the link's token
// (conference.js) and exposes `window.latticeApp` (api.js, docs/web-client.md).

import { App } from "./conference.js";

const app = new App();
/** @type {any} */ (window).latticeApp = app.api;
