// A lesson: the `lesson` scene part and its op types, a port of session/optypes/lesson.py, and
// lesson files (session/lesson_file.py). DOM-free; tested in Node against records and hashes
// the Python server computed (test/lesson.test.js).
//
// `lesson.go` makes a step current: the step's nodes are shown at their opacity and every other
// node hidden, its timeline segment is scheduled on the shared playback, and the step is
// recorded as current. The camera and the visible marks of the current step are the clients'
// part: a page that follows the lesson moves its camera to the step's when the step changes.

import { F64, OpRejected, floats, registerPart, segmentAt } from "../scene.js";

/**
 * @typedef {import("../scene.js").Scene} Scene
 * @typedef {{eye: number[], target: number[], up: number[], fov: number}} Camera
 * @typedef {object} Step
 * @property {string} step
 * @property {string} title
 * @property {string} text
 * @property {Camera} camera
 * @property {[string, number][]} nodes  the nodes shown and their opacity; others are hidden
 * @property {string[]} annotations  the pins shown
 * @property {string[]} incisions  the incision lines shown
 * @property {[number, number] | null} segment  timeline positions played on entering (s)
 * @typedef {{title: string, steps: Step[], current: string | null, started: number}} Lesson
 */

export const FILE_FORMAT = "lattice-lesson";
export const FILE_VERSION = 1;
/** The most steps a lesson holds (session/optypes/lesson.py MAX_STEPS). */
export const MAX_STEPS = 128;

/** @type {Lesson} */
const EMPTY = { title: "", steps: [], current: null, started: 0.0 };

/**
 * The scene's lesson (an empty one when it has none).
 * @param {Scene} scene
 * @returns {Lesson}
 */
export function lessonOf(scene) {
  return scene.parts.get("lesson") ?? EMPTY;
}

/**
 * The current step of the scene's lesson, or null.
 * @param {Scene} scene
 * @returns {Step | null}
 */
export function currentStep(scene) {
  const lesson = lessonOf(scene);
  return lesson.steps.find((s) => s.step === lesson.current) ?? null;
}

/**
 * @param {Scene} scene
 * @param {Lesson} lesson
 */
function setLesson(scene, lesson) {
  const empty = !lesson.title && !lesson.steps.length && lesson.current === null && lesson.started === 0;
  if (empty) scene.parts.delete("lesson");
  else scene.parts.set("lesson", lesson);
}

/**
 * A step from the normalised fields of a record.
 * @param {any} f
 * @returns {Step}
 */
function stepOf(f) {
  return {
    step: f.step,
    title: f.title,
    text: f.text,
    camera: { eye: [...f.camera.eye], target: [...f.camera.target], up: [...f.camera.up], fov: f.camera.fov },
    nodes: f.nodes.map((/** @type {[string, number]} */ [n, o]) => [n, o]),
    annotations: [...f.annotations],
    incisions: [...f.incisions],
    segment: f.segment === null ? null : [f.segment[0], f.segment[1]],
  };
}

/**
 * Throws not_found unless every node and mark the step names is in the scene.
 * @param {Scene} scene
 * @param {Step} step
 * @param {string} prefix
 */
function checkRefs(scene, step, prefix) {
  step.nodes.forEach(([node], i) => {
    if (!scene.nodes.has(node)) throw new OpRejected("not_found", `${prefix}nodes[${i}]=${node} is not a node of the scene`);
  });
  for (const [field, table] of /** @type {const} */ ([["annotations", scene.annotations], ["incisions", scene.incisions]])) {
    step[field].forEach((mark, i) => {
      if (!table.has(mark)) throw new OpRejected("not_found", `${prefix}${field}[${i}]=${mark} is not one of the scene's ${field}`);
    });
  }
}

/**
 * @param {Lesson} lesson
 * @param {string} id
 */
function stepNamed(lesson, id) {
  const step = lesson.steps.find((s) => s.step === id);
  if (!step) throw new OpRejected("not_found", `step=${id} is not a step of the lesson`);
  return step;
}

/** @type {Record<string, (scene: Scene, op: any) => void>} */
const HANDLERS = {
  "lesson.set"(scene, op) {
    const steps = op.steps.map(stepOf);
    steps.forEach((/** @type {Step} */ s, /** @type {number} */ i) => checkRefs(scene, s, `steps[${i}].`));
    setLesson(scene, { title: op.title, steps, current: null, started: 0.0 });
  },
  "lesson.step.add"(scene, op) {
    const lesson = lessonOf(scene);
    const step = stepOf(op);
    if (lesson.steps.some((s) => s.step === step.step)) throw new OpRejected("exists", `step=${step.step} already exists`);
    if (lesson.steps.length >= MAX_STEPS) throw new OpRejected("limit", `the lesson already has ${MAX_STEPS} steps`);
    checkRefs(scene, step, "");
    const index = op.index ?? lesson.steps.length;
    if (index > lesson.steps.length) {
      throw new OpRejected("out_of_range", `index=${index} is outside 0..${lesson.steps.length} (steps of the lesson)`);
    }
    const steps = [...lesson.steps.slice(0, index), step, ...lesson.steps.slice(index)];
    setLesson(scene, { ...lesson, steps });
  },
  "lesson.step.remove"(scene, op) {
    const lesson = lessonOf(scene);
    stepNamed(lesson, op.step);
    const current = lesson.current === op.step ? null : lesson.current;
    setLesson(scene, { ...lesson, steps: lesson.steps.filter((s) => s.step !== op.step), current });
  },
  "lesson.go"(scene, op) {
    const at = op.at;
    if (!(op.ts <= at && at <= op.ts + 60.0)) throw new OpRejected("out_of_range", `at=${at} is outside [ts, ts + 60.0]`);
    const lesson = lessonOf(scene);
    if (op.step === null) {
      if (lesson.current !== null) setLesson(scene, { ...lesson, current: null, started: at });
      return;
    }
    const step = stepNamed(lesson, op.step);
    const shown = new Map(step.nodes);
    for (const [id, node] of scene.nodes) {
      const opacity = shown.get(id);
      if (opacity === undefined) node.visible = false;
      else {
        node.visible = true;
        node.opacity = opacity;
      }
    }
    if (step.segment) scene.playback = scheduleSegment(scene.playback, step.segment, at);
    setLesson(scene, { ...lesson, current: step.step, started: at });
  },
};

/**
 * The shared playback after entering a step with `segment` at server time `at`
 * (session/optypes/lesson.py _schedule_segment): played at the newest rate from `start` at `at`,
 * paused at `end` when it gets there; held (start == end) from `at` on. Looping is off.
 * @param {Scene["playback"]} playback
 * @param {[number, number]} segment
 * @param {number} at
 * @returns {Scene["playback"]}
 */
function scheduleSegment(playback, [start, end], at) {
  const rate = playback.current[2];
  if (end === start) return { current: [false, start, rate, at], previous: [...segmentAt(playback, at)], loop: false };
  return { current: [false, end, rate, at + (end - start) / rate], previous: [true, start, rate, at], loop: false };
}

/** @param {Step} s */
const stepToWire = (s) => ({
  annotations: [...s.annotations],
  camera: { eye: floats(s.camera.eye), fov: new F64(s.camera.fov), target: floats(s.camera.target), up: floats(s.camera.up) },
  incisions: [...s.incisions],
  nodes: s.nodes.map(([n, o]) => [n, new F64(o)]),
  segment: s.segment === null ? null : floats(s.segment),
  step: s.step,
  text: s.text,
  title: s.title,
});

/** @param {Lesson} lesson */
function toWire(lesson) {
  return { current: lesson.current, started: new F64(lesson.started), steps: lesson.steps.map(stepToWire), title: lesson.title };
}

/**
 * @param {any} wire
 * @returns {Lesson}
 */
function fromWire(wire) {
  return { title: wire.title, steps: wire.steps.map(stepOf), current: wire.current, started: wire.started };
}

registerPart({ key: "lesson", handlers: HANDLERS, toWire, fromWire });

// -- lesson files (session/lesson_file.py) -------------------------------------------------------

/**
 * The lesson file of a scene's lesson: JSON text that reads back to the same lesson.
 * @param {Scene} scene
 */
export function writeLesson(scene) {
  const lesson = lessonOf(scene);
  const steps = lesson.steps.map((s) => ({
    step: s.step,
    title: s.title,
    text: s.text,
    camera: { eye: s.camera.eye, target: s.camera.target, up: s.camera.up, fov: s.camera.fov },
    nodes: s.nodes,
    annotations: s.annotations,
    incisions: s.incisions,
    segment: s.segment,
  }));
  return `${JSON.stringify({ format: FILE_FORMAT, version: FILE_VERSION, title: lesson.title, steps }, null, 2)}\n`;
}

/**
 * The `lesson.set` op of a lesson file, checked for its form (the server validates every field
 * and refuses the whole op if one is wrong, naming it).
 * @param {string} text
 * @throws {Error} naming what is wrong (not JSON, another format or version, an unknown key)
 */
export function readLesson(text) {
  /** @type {any} */
  let doc;
  try {
    doc = JSON.parse(text);
  } catch (err) {
    throw new Error(`the lesson file is not JSON: ${/** @type {Error} */ (err).message}`);
  }
  if (!doc || typeof doc !== "object" || Array.isArray(doc)) throw new Error("the lesson file is not a JSON object");
  if (doc.format !== FILE_FORMAT) throw new Error(`the file is not a lesson file (format is not "${FILE_FORMAT}")`);
  if (doc.version !== FILE_VERSION) throw new Error(`the lesson file has version ${doc.version}; this page reads version ${FILE_VERSION}`);
  for (const key of Object.keys(doc)) {
    if (!["format", "version", "title", "steps"].includes(key)) throw new Error(`the lesson file has an unknown key "${key}"`);
  }
  return { type: "lesson.set", title: doc.title ?? "", steps: doc.steps };
}

/**
 * A step id not yet used by the lesson (`step-N`).
 * @param {Lesson} lesson
 */
export function freshStepId(lesson) {
  const used = new Set(lesson.steps.map((s) => s.step));
  let n = lesson.steps.length + 1;
  while (used.has(`step-${n}`)) n += 1;
  return `step-${n}`;
}

/**
 * Which marks the scene's lesson shows: while a step is current, only the annotations and
 * incisions it names; otherwise all of them.
 * @param {Scene} scene
 * @returns {(kind: "annotations" | "incisions", id: string) => boolean}
 */
export function marksShown(scene) {
  const step = currentStep(scene);
  if (!step) return () => true;
  const shown = { annotations: new Set(step.annotations), incisions: new Set(step.incisions) };
  return (kind, id) => shown[kind].has(id);
}
