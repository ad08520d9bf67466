// Pieces of the conference view that need no browser: the hello boot.js encodes by hand, the
// permission table, and the Preparer's bookkeeping between the page and the model worker.

import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { decode, encode } from "@msgpack/msgpack";

import { encodeSimpleMap } from "../src/app/link.js";
import { Permissions } from "../src/app/permissions.js";
import { FIRST_N } from "../src/app/prepare.js";
import { Preparer } from "../src/app/preparer.js";
import { sha256Hex } from "../src/app/sha256.js";

const FROZEN = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "tests", "golden", "v1");

test("boot's hello encodes as @msgpack/msgpack encodes it", () => {
  for (const token of ["t", "x".repeat(31), "y".repeat(32), "z".repeat(300), "ü€🦴".repeat(20)]) {
    const hello = { t: "hello", v: 1, token, client: "web-abc", resume: null, inline_models: true };
    assert.deepEqual(encodeSimpleMap(hello), encode(hello));
    assert.deepEqual(decode(encodeSimpleMap(hello)), hello);
  }
  assert.throws(() => encodeSimpleMap({ v: 1.5 }), /not encodable/);
  assert.throws(() => encodeSimpleMap({ v: 300 }), /not encodable/);
});

test("permissions come from the welcome's table; before it nothing is allowed", () => {
  const table = { ops: { "node.opacity": ["viewer"] }, eph: { follow: ["editor"] }, own_only: {} };
  const p = new Permissions(table);
  assert.equal(p.mayApply("viewer", "node.opacity"), true);
  assert.equal(p.mayApply("host", "node.opacity"), false); // the table says so, not a constant
  assert.equal(p.mayApply("viewer", "playback.play"), false); // unknown to the table: no
  assert.equal(p.leads("editor"), true);
  assert.equal(p.leads("host"), false);
  assert.equal(p.mayApply(null, "node.opacity"), false);
  const before = new Permissions(undefined); // before the first welcome nothing is allowed
  assert.equal(before.mayApply("host", "node.opacity"), false);
  assert.equal(before.leads("presenter"), false);
  assert.equal(new Permissions({ ops: "nonsense" }).mayApply("host", "node.opacity"), false);
});

/** The frozen demo model's bytes and name. */
async function demo() {
  const bytes = new Uint8Array(await readFile(join(FROZEN, "lat", "demo_tolerance_canonical.lat")));
  return { bytes, sha: sha256Hex(bytes) };
}

test("without a worker the page prepares a model once, and refuses bytes that do not match", async () => {
  const { bytes, sha } = await demo();
  const preparer = new Preparer(null);
  let asked = 0;
  const source = async () => (asked++, bytes);
  const first = preparer.prepare(sha, source);
  assert.equal(preparer.prepare(sha, source), first);
  const model = await first;
  assert.equal(asked, 1);
  assert.equal(model.sha, sha);
  assert.equal(model.first.n, FIRST_N);
  assert.equal(model.first.positions.length, 3 * model.first.plan.nSplit);
  await assert.rejects(preparer.prepare("0".repeat(64), source), /do not match its sha256/);
});

/** A worker stand-in that records what the page posts. */
class FakeWorker {
  constructor() {
    /** @type {any[]} */
    this.posted = [];
    /** @type {((event: any) => void) | null} */
    this.onmessage = null;
    /** @type {(() => void) | null} */
    this.onerror = null;
    this.terminated = false;
  }

  /** @param {any} message */
  postMessage(message) {
    this.posted.push(message);
  }

  terminate() {
    this.terminated = true;
  }
}

test("a model the worker took from a frame is not sent to it again; its result is the page's", async () => {
  const { bytes, sha } = await demo();
  const worker = new FakeWorker();
  const preparer = new Preparer(/** @type {any} */ (worker), [{ t: "preparing", sha }]);
  let asked = 0;
  const pending = preparer.prepare(sha, async () => (asked++, bytes));
  await new Promise((resolve) => setTimeout(resolve, 10));
  assert.equal(asked, 0);
  assert.deepEqual(worker.posted, []);
  const model = { sha, decoded: {}, stencil: {}, first: { n: FIRST_N } };
  worker.onmessage?.({ data: { t: "prepared", model } });
  assert.equal(await pending, model);
});

test("when the worker fails, what it had is prepared on the page", async () => {
  const { bytes, sha } = await demo();
  const worker = new FakeWorker();
  const preparer = new Preparer(/** @type {any} */ (worker), [{ t: "preparing", sha }]);
  const pending = preparer.prepare(sha, async () => bytes);
  worker.onerror?.();
  const model = await pending;
  assert.equal(worker.terminated, true);
  assert.equal(model.sha, sha);
  assert.equal(model.first.n, FIRST_N);
});
