// The scene port on the ops the frozen v1 vectors predate (measurement annotations, node locks,
// incision edits, clamped playback segments): the Python scene's records and hashes, written
// during the run by tests/test_web_scene_ops.py. LATTICE_WEB_SCENE_OPS names the folder;
// without it the test has the repository's Python write one.

import assert from "node:assert/strict";
import { execFileSync } from "node:child_process";
import { existsSync, mkdtempSync } from "node:fs";
import { readFile, rm } from "node:fs/promises";
import { tmpdir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode } from "@msgpack/msgpack";

import { applyOp, emptyScene, encodeScene, sceneFromWire, sceneHash } from "../src/app/scene.js";

const repo = resolve(dirname(fileURLToPath(import.meta.url)), "../../..");
const python = process.env.LATTICE_PYTHON ?? join(repo, ".venv", "bin", "python");
const given = process.env.LATTICE_WEB_SCENE_OPS;
const skip = !given && !existsSync(python) && `LATTICE_WEB_SCENE_OPS not set and no Python at ${python}`;

/** @param {string} hex */
const bytes = (hex) => Uint8Array.from(hex.match(/../g) ?? [], (b) => parseInt(b, 16));

test("new op types give the Python scene hashes after every op", { skip }, async () => {
  let dir = given ?? "";
  if (!given) {
    dir = mkdtempSync(join(tmpdir(), "lattice-scene-ops-"));
    execFileSync(python, ["-m", "tests.test_web_scene_ops", dir], { cwd: repo, stdio: "inherit" });
  }
  try {
    const written = JSON.parse(await readFile(join(dir, "scene_ops.json"), "utf8"));
    const scene = emptyScene();
    written.steps.forEach((/** @type {{record: string, hash: string}} */ step, /** @type {number} */ k) => {
      const record = /** @type {any} */ (decode(bytes(step.record)));
      applyOp(scene, record);
      assert.equal(sceneHash(scene), step.hash, `after op ${k} (${record.type})`);
    });
    assert.deepEqual(encodeScene(scene), bytes(written.snapshot));
    assert.deepEqual(encodeScene(sceneFromWire(decode(bytes(written.snapshot)))), bytes(written.snapshot));
  } finally {
    if (!given) await rm(dir, { recursive: true, force: true });
  }
});
