// Lesson: the session's lesson as a list of steps, the current step's title and text, previous,
// next and any step for those who lead it (lesson.go), "add this view as a step", and the
// lesson as a file (import and export, docs/lesson-file.md).
//
// Every page follows the lesson: when the current step changes (a new lesson.go), the page
// moves its camera to the step's (unless "follow the lesson" is off); the step's nodes and
// timeline come with the scene, and overlays.js shows only the step's marks. The section also
// adds the lesson's calls to window.latticeApp (docs/web-client.md, "Lessons").

import { currentStep, freshStepId, lessonOf, readLesson, writeLesson } from "../optypes/lesson.js";
import { $, el, fill, toast } from "../ui.js";

/**
 * @typedef {import("../optypes/lesson.js").Step} Step
 * @typedef {import("../optypes/lesson.js").Camera} Camera
 * @typedef {import("../conference.js").App} App
 */

/**
 * Move the page's camera to a step's (as following a presenter's camera does).
 * @param {App} app
 * @param {Camera} camera
 */
function showCamera(app, camera) {
  const viewer = app.viewer;
  const cam = viewer.camera;
  viewer.framed = true; // models that load later keep the lesson's view
  cam.position.fromArray(camera.eye);
  cam.up.fromArray(camera.up);
  cam.fov = camera.fov;
  const distance = Math.hypot(...camera.eye.map((e, k) => e - camera.target[k]));
  cam.near = distance / 100;
  cam.far = distance * 100;
  cam.updateProjectionMatrix();
  viewer.orbit.target.fromArray(camera.target);
  viewer.orbit.update();
  viewer.render();
}

/**
 * The step "add this view" makes: the page's camera, the nodes shown and their opacity, the
 * marks on them that the page shows, and optionally the timeline held where it is.
 * @param {App} app
 * @param {{step?: string, title?: string, text?: string, hold?: boolean, index?: number}} options
 */
function stepFromView(app, options) {
  const scene = /** @type {import("../scene.js").Scene} */ (app.scene);
  const cam = app.viewer.camera;
  const nodes = [...scene.nodes].filter(([, n]) => n.visible).map(([id, n]) => [id, n.opacity]);
  const shown = new Set(nodes.map(([id]) => id));
  const current = currentStep(scene);
  const visible = (/** @type {"annotations" | "incisions"} */ kind, /** @type {string} */ id) =>
    current === null || current[kind].includes(id);
  const annotations = [...scene.annotations].filter(([k, a]) => shown.has(a.anchor[0]) && visible("annotations", k)).map(([k]) => k);
  const incisions = [...scene.incisions].filter(([k, i]) => shown.has(i.node) && visible("incisions", k)).map(([k]) => k);
  const { position } = app.timeline();
  return {
    type: "lesson.step.add",
    step: options.step ?? freshStepId(lessonOf(scene)),
    title: options.title ?? "",
    text: options.text ?? "",
    camera: { eye: cam.position.toArray(), target: app.viewer.orbit.target.toArray(), up: cam.up.toArray(), fov: cam.fov },
    nodes,
    annotations,
    incisions,
    segment: options.hold ? [position, position] : null,
    ...(options.index === undefined ? {} : { index: options.index }),
  };
}

/** Offer `text` as a download named `name`. @param {string} name @param {string} text */
function download(name, text) {
  const url = URL.createObjectURL(new Blob([text], { type: "application/json" }));
  const link = el("a", { href: url, download: name });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** @type {import("../panels.js").PanelFactory} */
export function lessonPanel(app) {
  const section = $("lesson-section");
  /** The step (and the time it was entered) whose camera this page last applied. */
  let followed = "";
  /** The list as last drawn (steps, current), so that a redraw does not swallow a click. */
  let drawn = "";

  /** Go to a step by id (null leaves the lesson). @param {string | null} step */
  const go = (step) => app.submit({ type: "lesson.go", step });
  /** The step `delta` places from the current one (the first when none is current). @param {number} delta */
  const goBy = (delta) => {
    const lesson = lessonOf(/** @type {any} */ (app.scene));
    if (!lesson.steps.length) return Promise.resolve(null);
    const at = lesson.steps.findIndex((s) => s.step === lesson.current);
    const index = at < 0 ? 0 : Math.min(Math.max(at + delta, 0), lesson.steps.length - 1);
    return go(lesson.steps[index].step);
  };
  const importText = async (/** @type {string} */ text) => app.submit(readLesson(text));

  $("lesson-prev").onclick = () => goBy(-1).catch(() => {});
  $("lesson-next").onclick = () => goBy(1).catch(() => {});
  $("lesson-add").onclick = () => {
    const title = /** @type {HTMLInputElement} */ ($("lesson-step-title"));
    const hold = /** @type {HTMLInputElement} */ ($("lesson-hold")).checked;
    app.submit(stepFromView(app, { title: title.value, hold })).then(() => (title.value = "")).catch(() => {});
  };
  $("lesson-export").onclick = () => app.scene && download("lesson.json", writeLesson(app.scene));
  const file = /** @type {HTMLInputElement} */ ($("lesson-file"));
  $("lesson-import").onclick = () => file.click();
  file.onchange = async () => {
    const chosen = file.files?.[0];
    file.value = "";
    if (!chosen) return;
    try {
      await importText(await chosen.text());
    } catch (err) {
      toast(/** @type {Error} */ (err).message ?? String(err));
    }
  };
  const follow = /** @type {HTMLInputElement} */ ($("lesson-follow"));
  follow.onchange = () => {
    followed = "";
    if (follow.checked) update();
  };

  Object.assign(app.api, {
    /** The lesson: title, steps (id, title, text, camera, nodes, marks, segment) and the current step. */
    lesson: () => {
      const lesson = app.scene ? lessonOf(app.scene) : null;
      return lesson && { title: lesson.title, current: lesson.current, started: lesson.started, steps: lesson.steps };
    },
    lessonGo: go,
    lessonNext: () => goBy(1),
    lessonPrevious: () => goBy(-1),
    /** Add the page's view as a step. @param {{step?: string, title?: string, text?: string, hold?: boolean, index?: number}} [options] */
    addStepFromView: (options = {}) => app.submit(stepFromView(app, options)),
    removeStep: (/** @type {string} */ step) => app.submit({ type: "lesson.step.remove", step }),
    exportLesson: () => (app.scene ? writeLesson(app.scene) : null),
    importLesson: importText,
    /** Whether this page follows the lesson's cameras. @param {boolean} on */
    followLesson: (on) => {
      follow.checked = on;
      follow.onchange?.(new Event("change"));
    },
  });

  function update() {
    const scene = app.scene;
    const lesson = scene ? lessonOf(scene) : null;
    section.hidden = !lesson || (!lesson.steps.length && !app.permissions.mayApply(app.role, "lesson.step.add"));
    if (!scene || !lesson) return;
    const step = currentStep(scene);
    const key = step ? `${step.step}@${lesson.started}` : "";
    if (step && key !== followed && follow.checked) showCamera(app, step.camera);
    followed = key;
    $("lesson-title").textContent = lesson.title || "Lesson";
    const at = lesson.steps.findIndex((s) => s.step === lesson.current);
    $("lesson-where").textContent = lesson.steps.length ? `step ${at + 1 || "-"} of ${lesson.steps.length}` : "no steps yet";
    $("lesson-step-name").textContent = step ? step.title || step.step : "";
    $("lesson-text").textContent = step ? step.text : "";
    const list = JSON.stringify([lesson.steps.map((s) => [s.step, s.title]), lesson.current]);
    if (list === drawn) return;
    drawn = list;
    fill($("lesson-steps"), lesson.steps.map((s, i) => {
      const button = el("button", { type: "button", className: "stage link" }, `${i + 1}. ${s.title || s.step}`);
      button.dataset.op = "lesson.go";
      button.onclick = () => go(s.step).catch(() => {});
      const remove = el("button", { type: "button", className: "stage edit", title: `remove step ${s.step}` }, "x");
      remove.dataset.op = "lesson.step.remove";
      remove.onclick = () => app.submit({ type: "lesson.step.remove", step: s.step }).catch(() => {});
      const item = el("li", { className: s.step === lesson.current ? "current" : "" }, button, remove);
      item.dataset.step = s.step;
      return item;
    }));
  }

  return { update };
}
