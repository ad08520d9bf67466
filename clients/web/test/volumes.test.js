// The volumes part (src/app/optypes/volumes.js) against the Python server: the same stamped
// records give the same canonical hash after every op, and slice images are placed where
// lattice_core/volume/slices.py slice_placement puts them (tests/golden/v1/parts/volumes.json,
// written once by tests/golden/make_golden.py).

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode } from "@msgpack/msgpack";

import "../src/app/optypes/index.js";
import { slicePlacement, volumesOf } from "../src/app/optypes/volumes.js";
import { OpRejected, applyOp, emptyScene, encodeScene, sceneFromWire, sceneHash } from "../src/app/scene.js";

const GOLDEN = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1", "parts", "volumes.json");

/** @param {string} hex */
const bytes = (hex) => Uint8Array.from(hex.match(/../g) ?? [], (b) => parseInt(b, 16));

const golden = JSON.parse(await readFile(GOLDEN, "utf8"));

test("volume op hashes match the server after every op", () => {
  const scene = emptyScene();
  golden.steps.forEach((/** @type {{record: string, hash: string}} */ step, /** @type {number} */ k) => {
    const record = /** @type {any} */ (decode(bytes(step.record)));
    applyOp(scene, record);
    assert.equal(sceneHash(scene), step.hash, `after op ${k} (${record.type})`);
  });
  assert.deepEqual(encodeScene(scene), bytes(golden.snapshot));
  const again = sceneFromWire(decode(bytes(golden.snapshot)));
  assert.deepEqual(encodeScene(again), bytes(golden.snapshot));
  assert.equal(volumesOf(again).get("ct2")?.slices.axial.index, 15);
});

test("slice ops that do not fit are refused and change nothing", () => {
  const scene = emptyScene();
  for (const step of golden.steps.slice(0, 3)) applyOp(scene, decode(bytes(step.record)));
  const before = sceneHash(scene);
  const stamp = { seq: 99, ts: 3000, by: "p-host", client: null, cseq: null };
  assert.throws(() => applyOp(scene, { type: "volume.slice", volume: "ct", axis: "axial", index: 30, ...stamp }), (err) =>
    err instanceof OpRejected && /index=30 is outside 0..29/.test(err.message));
  assert.throws(() => applyOp(scene, { type: "volume.window", volume: "mr", window: 1, level: 0, ...stamp }), /not_found/);
  assert.equal(sceneHash(scene), before);
});

test("slice images are placed as the Python core places them", () => {
  for (const c of golden.placements) {
    const p = slicePlacement(c.affine, c.shape, c.axis, c.index);
    const m = c.pixel_to_world; // row-major: columns are col, row, normal, origin
    const want = (/** @type {number} */ k) => [m[k], m[4 + k], m[8 + k]];
    const where = `affine ${c.affine} axis ${c.axis} index ${c.index}`;
    for (const [got, k] of /** @type {[number[], number][]} */ ([[p.col, 0], [p.row, 1], [p.normal, 2], [p.origin, 3]])) {
      got.forEach((x, i) => assert.ok(Math.abs(x - want(k)[i]) < 1e-12, `${where}: column ${k} ${got} != ${want(k)}`));
    }
  }
  assert.ok(golden.placements.length >= 24);
});
