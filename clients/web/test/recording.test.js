// The .lrec reader and player port against the Python ones: recordings written by the Python
// Recorder during the run (tests/test_web_replay.py), with the Python Player's scene hash and
// seq at a walk of positions and the Python reader's damage reports. LATTICE_WEB_REPLAY names
// the folder; without it the test has the repository's Python write one.

import assert from "node:assert/strict";
import { execFileSync } from "node:child_process";
import { existsSync, mkdtempSync } from "node:fs";
import { readFile, rm } from "node:fs/promises";
import { tmpdir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { after, before, test } from "node:test";
import { fileURLToPath } from "node:url";

import { sha256Hex } from "../src/app/sha256.js";
import { Player, RecordingError, crc32, inflate, readRecording, transportPosition } from "../src/app/recording.js";

const repo = resolve(dirname(fileURLToPath(import.meta.url)), "../../..");
const python = process.env.LATTICE_PYTHON ?? join(repo, ".venv", "bin", "python");
const given = process.env.LATTICE_WEB_REPLAY;
const skip = !given && !existsSync(python) && `LATTICE_WEB_REPLAY not set and no Python at ${python}`;

/** @type {string} */
let dir = given ?? "";
/** @type {any} */
let manifest;

before(async () => {
  if (skip) return;
  if (!given) {
    dir = mkdtempSync(join(tmpdir(), "lattice-replay-"));
    execFileSync(python, ["-m", "tests.test_web_replay", dir], { cwd: repo, stdio: "inherit" });
  }
  manifest = JSON.parse(await readFile(join(dir, "manifest.json"), "utf8"));
});

after(async () => {
  if (!given && dir) await rm(dir, { recursive: true, force: true });
});

/** @param {string} file */
const load = async (file) => new Uint8Array(await readFile(join(dir, file)));

test("player hashes equal the Python Player's along a walk of positions", { skip }, async () => {
  for (const c of manifest.cases) {
    const recording = readRecording(await load(c.file));
    assert.equal(recording.nOps, c.n_ops, c.name);
    assert.equal(recording.startSeq, c.start_seq, c.name);
    assert.equal(recording.duration, c.duration, c.name);
    assert.deepEqual(recording.keyframes.map((k) => [k.seq, k.offset]), c.keyframes, c.name);
    assert.deepEqual([...recording.models.keys()].sort(), c.models, c.name);
    assert.deepEqual(recording.header.meta, c.meta, c.name);
    const player = await Player.open(recording);
    for (const [k, step] of c.steps.entries()) {
      await player.seek(step.position);
      const where = `${c.name} step ${k} at ${step.position} s`;
      assert.equal(player.index, step.index, where);
      assert.equal(player.seq, step.seq, where);
      assert.equal(player.sceneHash(), step.hash, where);
    }
  }
});

test("damaged recordings stop where the Python reader stops, with its report", { skip }, async () => {
  let damaged = 0;
  for (const c of manifest.cases) {
    const recording = readRecording(await load(c.file));
    if (c.damage === null) {
      assert.equal(recording.damage, null, c.name);
      continue;
    }
    damaged += 1;
    const damage = /** @type {import("../src/app/recording.js").Damage} */ (recording.damage);
    assert.equal(damage.offset, c.damage.offset, c.name);
    assert.equal(damage.ops, c.damage.ops, c.name);
    assert.equal(damage.lastSeq, c.damage.last_seq, c.name);
    assert.equal(damage.message, c.damage.message, c.name);
  }
  assert.ok(damaged >= 5);
  for (const u of manifest.unusable) {
    const data = await load(u.file);
    assert.throws(() => readRecording(data), (err) => err instanceof RecordingError && err.message === u.error, u.name);
  }
});

test("a move while another runs coalesces to the last target", { skip }, async () => {
  const talk = manifest.cases.find((/** @type {any} */ c) => c.name === "talk");
  const player = await Player.open(readRecording(await load(talk.file)));
  const last = talk.steps[talk.steps.length - 1];
  const moves = [player.seek(talk.duration * 0.9), player.seek(talk.duration * 0.2), player.seek(last.position)];
  await Promise.all(moves);
  assert.equal(player.sceneHash(), last.hash);
  await assert.rejects(player.moveTo(player.nOps + 1), RangeError);
});

test("a keyframe whose scene does not match its hash is refused when used", { skip }, async () => {
  const talk = manifest.cases.find((/** @type {any} */ c) => c.name === "talk");
  const recording = readRecording(await load(talk.file));
  const keyframe = recording.keyframes[3];
  keyframe.hash = "0".repeat(64);
  const player = await Player.open(recording);
  await player.moveTo(player.nOps);
  const end = player.sceneHash();
  // Backwards: through the keyframe at or before the target.
  await assert.rejects(player.moveTo(keyframe.seq + 1), /keyframe seq \d+ \(byte \d+\): the scene hashes to/);
  assert.equal(player.index, player.nOps); // nothing half-applied
  assert.equal(player.sceneHash(), end);
  keyframe.compressed = keyframe.compressed.subarray(0, 40);
  await assert.rejects(recording.keyframeScene(keyframe), /the scene does not decompress/);
});

test("crc32 and inflate agree with zlib", async () => {
  const { crc32: zcrc, deflateSync } = await import("node:zlib");
  const data = Uint8Array.from({ length: 5000 }, (_, i) => (i * 7919) & 255);
  assert.equal(crc32(data), zcrc(data));
  assert.equal(crc32(data.subarray(100), crc32(data.subarray(0, 100))), zcrc(data));
  const packed = deflateSync(data);
  assert.equal(sha256Hex(await inflate(packed, 1 << 20)), sha256Hex(data));
  await assert.rejects(inflate(packed, 4000), /over 4000 bytes/);
});

test("transport position clamps, holds when paused and wraps when looping", () => {
  const playing = { current: /** @type {[boolean, number, number, number]} */ ([true, 10, 2, 100]), previous: null, loop: false };
  assert.equal(transportPosition(playing, 103, 60), 16);
  assert.equal(transportPosition(playing, 200, 60), 60);
  assert.equal(transportPosition({ ...playing, loop: true }, 130, 60), 10);
  /** @type {import("../src/app/scene.js").Scene["playback"]} */
  const scheduled = { current: [false, 30, 1, 100], previous: [true, 10, 2, 90], loop: false };
  assert.equal(transportPosition(scheduled, 99, 60), 28); // the previous segment until the anchor
  assert.equal(transportPosition(scheduled, 105, 60), 30);
  assert.equal(transportPosition(scheduled, 105, 0), 0);
});
