// The .lat decoder against the Python codec: the frozen tests/golden/v1 streams (and v1/lat,
// every flag and the surface zoo), and the rejection rules of docs/format.md (every strict
// prefix, an extra byte, a flipped header).

import assert from "node:assert/strict";
import { readFile, readdir } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { CodecError, decodeLattice } from "../src/lattice/codec/index.js";
import { checkLat } from "./golden-check.js";

const here = dirname(fileURLToPath(import.meta.url));
const FROZEN = join(here, "..", "..", "..", "tests", "golden", "v1");

/**
 * Pairs (name, bytes, expected decoded JSON) of a folder of NAME.lat + NAME.json.
 * @param {string} folder
 */
async function cases(folder) {
  const names = (await readdir(folder)).filter((f) => f.endsWith(".lat")).sort();
  return Promise.all(names.map(async (name) => {
    const bytes = new Uint8Array(await readFile(join(folder, name)));
    const meta = JSON.parse(await readFile(join(folder, name.replace(/\.lat$/, ".json")), "utf8"));
    return { name, bytes, want: meta.decoded };
  }));
}

test("frozen v1 golden vectors decode exactly", async () => {
  const all = await cases(FROZEN);
  assert.ok(all.length >= 5, `only ${all.length} golden .lat files in ${FROZEN}`);
  for (const { name, bytes, want } of all) assert.deepEqual(checkLat(bytes, want, name), []);
});

test("frozen v1 streams with every flag and of the surface zoo decode exactly", async () => {
  const all = await cases(join(FROZEN, "lat"));
  assert.ok(all.length >= 10, `only ${all.length} golden .lat files in ${FROZEN}/lat`);
  for (const { name, bytes, want } of all) assert.deepEqual(checkLat(bytes, want, name), []);
});

test("every strict prefix, an extra byte and a flipped header are rejected", async () => {
  for (const { name, bytes } of await cases(FROZEN)) {
    for (let n = 0; n < bytes.length; n++) {
      assert.throws(() => decodeLattice(bytes.subarray(0, n)), CodecError, `${name}: prefix ${n}`);
    }
    const longer = new Uint8Array(bytes.length + 1);
    longer.set(bytes);
    assert.throws(() => decodeLattice(longer), /unexpected bytes/, name);
    for (const [at, message] of /** @type {[number, RegExp][]} */ ([[0, /magic/], [4, /version/], [5, /flags|checksum/]])) {
      const bad = bytes.slice();
      bad[at] ^= at === 5 ? 0x80 : 0x01;
      assert.throws(() => decodeLattice(bad), message, `${name}: flipped byte ${at}`);
    }
    const corrupt = bytes.slice();
    corrupt[corrupt.length - 6] ^= 0x10;
    assert.throws(() => decodeLattice(corrupt), /checksum/, `${name}: payload bit flip`);
  }
});

test("limits are checked before decoding", async () => {
  const [{ bytes }] = await cases(FROZEN);
  assert.throws(() => decodeLattice(bytes, { maxVertices: 1 }), /vertex_count.*exceeds limit 1/);
});
