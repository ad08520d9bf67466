// Golden vectors from the Python core: set LATTICE_WEB_GOLDEN to a folder written by
// tests/web_support.py (tests/test_web_golden.py does that and runs this file).

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { join } from "node:path";
import { test } from "node:test";

import { checkModel, decodeArray } from "./golden-check.js";

const dir = process.env.LATTICE_WEB_GOLDEN;

test("surface golden vectors match the Python core", { skip: !dir && "LATTICE_WEB_GOLDEN not set" }, async (t) => {
  const folder = /** @type {string} */ (dir);
  const manifest = JSON.parse(await readFile(join(folder, "manifest.json"), "utf8"));
  assert.equal(manifest.format, 1);
  assert.ok(manifest.models.length > 0, "manifest lists no models");
  /** @param {import("./golden-check.js").ArraySpec} spec */
  const load = async (spec) => {
    const bytes = await readFile(join(folder, spec.file));
    return decodeArray(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength), spec);
  };
  for (const model of manifest.models) {
    await t.test(model.name, async () => {
      const result = await checkModel(model, load);
      assert.deepEqual(result.failures, []);
      assert.equal(result.levels, model.levels.length);
    });
  }
});
