// The op types and scene parts added to the core of scene.js, one module each (the browser's
// side of session/optypes/): importing this module registers them all. A new part is a module
// here and one import below.

import "./motion.js";
import "./volumes.js";
import "./lesson.js";
