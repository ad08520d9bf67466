// The rounding and tessellation port against the frozen surface golden vectors the Python core
// wrote once (tests/golden/v1/surfaces; tests/golden/make_golden.py).

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";
import { gunzipSync } from "node:zlib";

import { TOLERANCE, checkModel, floatArray } from "./golden-check.js";

const FOLDER = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1", "surfaces");

test("surface golden vectors match the Python core", async (t) => {
  const manifest = JSON.parse(await readFile(join(FOLDER, "manifest.json"), "utf8"));
  assert.equal(manifest.format, 1);
  assert.equal(manifest.tolerance, TOLERANCE);
  assert.ok(manifest.models.length >= 8, `the manifest lists ${manifest.models.length} models`);
  for (const model of manifest.models) {
    await t.test(model.name, async () => {
      const floats = floatArray(gunzipSync(await readFile(join(FOLDER, model.file))));
      const result = checkModel(model, floats);
      assert.deepEqual(result.failures, []);
      assert.equal(result.levels, model.levels.length);
    });
  }
});
