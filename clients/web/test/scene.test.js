// The scene port against the Python server: the same stamped records give the same canonical
// hash after every op (the frozen tests/golden/v1/scene/scene.json, written once by
// tests/golden/make_golden.py), and pure checks that need no golden file.

import assert from "node:assert/strict";
import { createHash } from "node:crypto";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode } from "@msgpack/msgpack";

import {
  OpRejected,
  applyOp,
  emptyScene,
  encodeScene,
  nodeMatrix,
  playbackPosition,
  sceneFromWire,
  sceneHash,
} from "../src/app/scene.js";
import { sha256Hex } from "../src/app/sha256.js";

const GOLDEN = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1", "scene", "scene.json");

/** @param {string} hex */
const bytes = (hex) => Uint8Array.from(hex.match(/../g) ?? [], (b) => parseInt(b, 16));

test("scene hashes match the server after every op", async () => {
  const golden = JSON.parse(await readFile(GOLDEN, "utf8"));
  assert.ok(golden.steps.length >= 50, `only ${golden.steps.length} records`);
  const scene = emptyScene();
  golden.steps.forEach((/** @type {{record: string, hash: string}} */ step, /** @type {number} */ k) => {
    const record = decode(bytes(step.record));
    applyOp(scene, record);
    assert.equal(sceneHash(scene), step.hash, `after op ${k} (${/** @type {any} */ (record).type})`);
  });
  assert.deepEqual(encodeScene(scene), bytes(golden.snapshot));
  const again = sceneFromWire(decode(bytes(golden.snapshot)));
  assert.deepEqual(encodeScene(again), bytes(golden.snapshot));
});

test("sha256 matches node:crypto", () => {
  for (const n of [0, 3, 55, 56, 64, 119, 1000]) {
    const data = Uint8Array.from({ length: n }, (_, i) => (i * 131 + 17) & 255);
    assert.equal(sha256Hex(data), createHash("sha256").update(data).digest("hex"));
  }
});

test("ops that do not fit are refused and change nothing", () => {
  const scene = emptyScene();
  const before = sceneHash(scene);
  assert.throws(() => applyOp(scene, { type: "node.opacity", node: "x", opacity: 0.5 }), OpRejected);
  assert.throws(() => applyOp(scene, { type: "nope" }), /unknown_type/);
  assert.equal(sceneHash(scene), before);
});

test("playback position and node matrices follow tracks, parents and loops", () => {
  const scene = emptyScene();
  const info = { n_vertices: 8, n_edges: 12, n_patches: 24 };
  const base = { model: "m", name: "", opacity: 1, visible: true, color: [1, 1, 1], model_info: info };
  const eye = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
  applyOp(scene, { type: "node.add", node: "a", parent: null, transform: [...eye.slice(0, 3), 5, ...eye.slice(4)], ...base });
  applyOp(scene, { type: "node.add", node: "b", parent: "a", transform: eye, ...base });
  applyOp(scene, { type: "track.add", track: "t", node: "b", times: [0, 2], poses: [[0, 0, 0, 1, 0, 0, 0], [4, 0, 0, 1, 0, 0, 0]] });
  applyOp(scene, { type: "playback.play", loop: true, ts: 10, at: 10 });
  assert.equal(playbackPosition(scene, 11), 1);
  assert.equal(playbackPosition(scene, 12.5), 0.5); // wrapped
  const m = nodeMatrix(scene, "b", 11);
  assert.equal(m[3], 5 + 2); // parent x + half the track
  assert.throws(() => applyOp(scene, { type: "playback.seek", position: 1, ts: 20, at: 100 }), /out_of_range/);
});
