// Constants build.mjs defines in the bundles (absent under Node's tests).

/** URL of the model worker's script (src/app/worker.js, built). */
declare const LATTICE_WORKER: string | undefined;
