// Recorded motion (src/app/optypes/motion.js) against the Python server: the same stamped
// records give the same canonical hash after every op, and every trail's path is the one
// session/trails.py computes (tests/golden/v1/parts/motion.json, written once by
// tests/golden/make_golden.py).

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode } from "@msgpack/msgpack";

import "../src/app/optypes/index.js";
import { trailPath, trailTimes, trailsOf } from "../src/app/optypes/motion.js";
import { OpRejected, applyOp, emptyScene, encodeScene, sceneFromWire, sceneHash } from "../src/app/scene.js";

const GOLDEN = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1", "parts", "motion.json");

/** @param {string} hex */
const bytes = (hex) => Uint8Array.from(hex.match(/../g) ?? [], (b) => parseInt(b, 16));

const golden = JSON.parse(await readFile(GOLDEN, "utf8"));

/** The scene after the golden records (all of them, or the first `count`). */
function replayed(count = golden.steps.length) {
  const scene = emptyScene();
  for (const step of golden.steps.slice(0, count)) applyOp(scene, decode(bytes(step.record)));
  return scene;
}

test("motion op hashes match the server after every op", () => {
  const scene = emptyScene();
  golden.steps.forEach((/** @type {{record: string, hash: string}} */ step, /** @type {number} */ k) => {
    const record = /** @type {any} */ (decode(bytes(step.record)));
    applyOp(scene, record);
    assert.equal(sceneHash(scene), step.hash, `after op ${k} (${record.type})`);
  });
  assert.deepEqual(encodeScene(scene), bytes(golden.snapshot));
  const again = sceneFromWire(decode(bytes(golden.snapshot)));
  assert.deepEqual(encodeScene(again), bytes(golden.snapshot));
  assert.deepEqual([...trailsOf(again).keys()].sort(), ["condyle", "incisor", "nasion2"]);
  assert.equal(again.tracks.get("open")?.times.length, 11);
});

test("trail paths are the server's", () => {
  const scene = replayed();
  for (const [id, want] of Object.entries(golden.paths)) {
    const { times, points } = trailPath(scene, id);
    assert.deepEqual(times, want.times, `${id}: sample times`);
    let worst = 0;
    points.forEach((x, k) => (worst = Math.max(worst, Math.abs(x - want.points[k]))));
    assert.ok(worst < 1e-9, `${id}: points differ by ${worst} mm`);
  }
  assert.equal(trailTimes(scene, "head").length, 257); // the grid alone: no track moves it
});

test("motion ops that do not fit are refused and change nothing", () => {
  const scene = replayed();
  const before = sceneHash(scene);
  const stamp = { seq: 99, ts: 3000, by: "p-host", client: null, cseq: null };
  const refusals = [
    [{ type: "track.extend", track: "open", times: [1.0], poses: [[0, 0, 0, 1, 0, 0, 0]] }, /not after the track's last time/],
    [{ type: "track.extend", track: "nope", times: [9], poses: [[0, 0, 0, 1, 0, 0, 0]] }, /not_found/],
    [{ type: "trail.add", trail: "incisor", node: "jaw", point: [0, 0, 0], name: "", color: [1, 1, 1] }, /exists/],
    [{ type: "trail.add", trail: "x", node: "tool", point: [0, 0, 0], name: "", color: [1, 1, 1] }, /not_found/],
    [{ type: "trail.remove", trail: "nasion" }, /not_found/],
  ];
  for (const [op, why] of refusals) {
    assert.throws(() => applyOp(scene, { ...op, ...stamp }), (err) => err instanceof OpRejected && /** @type {RegExp} */ (why).test(err.message));
  }
  assert.equal(sceneHash(scene), before);
});
