// The lesson part (src/app/optypes/lesson.js) against the Python server: the same stamped
// records give the same canonical hash after every op (tests/golden/v1/parts/lesson.json,
// written once by tests/golden/make_golden.py), a step that does not fit changes nothing, and
// lesson files written here read back to the op that installs the same lesson.

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode } from "@msgpack/msgpack";

import "../src/app/optypes/index.js";
import { currentStep, lessonOf, marksShown, readLesson, writeLesson } from "../src/app/optypes/lesson.js";
import { OpRejected, applyOp, emptyScene, encodeScene, playbackPosition, sceneFromWire, sceneHash } from "../src/app/scene.js";

const GOLDEN = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1", "parts", "lesson.json");

/** @param {string} hex */
const bytes = (hex) => Uint8Array.from(hex.match(/../g) ?? [], (b) => parseInt(b, 16));

const golden = JSON.parse(await readFile(GOLDEN, "utf8"));
/** @type {any[]} */
const records = golden.steps.map((/** @type {{record: string}} */ s) => decode(bytes(s.record)));

test("lesson op hashes match the server after every op", () => {
  const scene = emptyScene();
  records.forEach((record, k) => {
    applyOp(scene, record);
    assert.equal(sceneHash(scene), golden.steps[k].hash, `after op ${k} (${record.type} ${record.step ?? ""})`);
  });
  assert.deepEqual(encodeScene(scene), bytes(golden.snapshot));
  const again = sceneFromWire(decode(bytes(golden.snapshot)));
  assert.deepEqual(encodeScene(again), bytes(golden.snapshot));
  assert.equal(lessonOf(again).title, "Again");
});

test("a step plays its segment and shows only its marks", () => {
  const scene = emptyScene();
  const at = records.findIndex((r) => r.type === "lesson.go" && r.step === "b");
  for (const record of records.slice(0, at + 1)) applyOp(scene, record);
  const go = records[at];
  assert.equal(currentStep(scene)?.step, "b");
  assert.equal(playbackPosition(scene, go.at + 1.0), 1.5);
  assert.equal(playbackPosition(scene, go.at + 100.0), 4.0);
  assert.equal(scene.nodes.get("face")?.visible, false);
  const shows = marksShown(scene);
  assert.equal(shows("annotations", "bow"), true);
  assert.equal(shows("incisions", "other"), false);
});

test("ops that do not fit are refused and change nothing", () => {
  const scene = emptyScene();
  const set = records.findIndex((r) => r.type === "lesson.set");
  for (const record of records.slice(0, set + 1)) applyOp(scene, record);
  const before = sceneHash(scene);
  const last = records[set];
  const bad = [
    [{ ...last, type: "lesson.go", step: "zz", at: last.ts }, "not_found"],
    [{ ...last, type: "lesson.step.add", ...last.steps[0], index: null }, "exists"],
    [{ ...last, type: "lesson.step.add", ...last.steps[0], step: "new", index: 9 }, "out_of_range"],
    [{ ...last, type: "lesson.step.add", ...last.steps[0], step: "new", index: null, nodes: [["skull", 1]] }, "not_found"],
    [{ ...last, type: "lesson.step.remove", step: "zz" }, "not_found"],
    [{ ...last, steps: [{ ...last.steps[0], incisions: ["nope"] }] }, "not_found"],
    [{ ...last, type: "lesson.go", step: "a", at: last.ts - 1 }, "out_of_range"],
  ];
  for (const [op, code] of bad) {
    assert.throws(() => applyOp(scene, op), (/** @type {any} */ err) => err instanceof OpRejected && err.code === code);
    assert.equal(sceneHash(scene), before);
  }
});

test("a written lesson file reads back to the same lesson", () => {
  const scene = emptyScene();
  const set = records.findIndex((r) => r.type === "lesson.set");
  for (const record of records.slice(0, set + 3)) applyOp(scene, record);
  const text = writeLesson(scene);
  const op = readLesson(text);
  const other = emptyScene();
  for (const record of records.slice(0, set)) applyOp(other, record);
  applyOp(other, { ...op, steps: op.steps.map((/** @type {any} */ s) => ({ title: "", text: "", nodes: [], annotations: [], incisions: [], segment: null, ...s })) });
  assert.deepEqual(lessonOf(other).steps, lessonOf(scene).steps);
  assert.throws(() => readLesson("{"), /not JSON/);
  assert.throws(() => readLesson('{"format": "lattice-lesson", "version": 2}'), /version 2/);
  assert.throws(() => readLesson('{"format": "lattice-lesson", "version": 1, "steps": [], "x": 1}'), /unknown key "x"/);
});
