// Reading and playing a .lrec recording (docs/format.md section 13): a port of replay/format.py
// (the reader) and the seek logic of replay/player.py. DOM-free; tested in Node against
// recordings the Python Recorder writes during the test run.
//
// The reader checks every frame's CRC-32 and stops at the first problem: everything before it
// plays, and `recording.damage` says where and why, worded as the Python reader words it. Only
// a file whose beginning is unusable throws RecordingError. Keyframe scenes are zlib (RFC 1950),
// which the Compression Streams API inflates natively as "deflate"; so reading is synchronous
// and only a jump through a keyframe is asynchronous.

import { decode } from "@msgpack/msgpack";

import { OpRejected, applyOp, emptyScene, sceneFromWire, sceneHash } from "./scene.js";
import { sha256Hex } from "./sha256.js";

const MAGIC = [0x4c, 0x52, 0x45, 0x43]; // "LREC"
const VERSION = 1;
const PRELUDE_SIZE = 8;
const FRAME_SIZE = 9; // kind u8, length u32, crc32 u32
const KIND_HEADER = 0x48;
const KIND_MODEL = 0x4d;
const KIND_KEYFRAME = 0x4b;
const KIND_OP = 0x4f;
const KIND_INDEX = 0x58;
/** @type {Record<number, string>} */
const KIND_NAMES = {
  [KIND_HEADER]: "header",
  [KIND_MODEL]: "model",
  [KIND_KEYFRAME]: "keyframe",
  [KIND_OP]: "op",
  [KIND_INDEX]: "index",
};
/** Decompressed keyframe scenes above this are refused: scene_bytes of docs/format.md 13.2. */
export const MAX_SCENE_BYTES = 8 * 2 ** 20;
const KEYFRAME_CACHE = 8; // inflated, hash-checked keyframe scenes kept per recording
/** Moving forward by at most this many ops applies them to the current scene (player.py). */
export const INCREMENTAL_OPS = 2000;
const SHA_RE = /^[0-9a-f]{64}$/;

/**
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {object} Header
 * @property {string} session
 * @property {number} created
 * @property {Record<string, any>} meta
 * @property {number} t0  server time at recording position 0
 * @property {number} startSeq  seq of the scene the recording starts from
 * @property {string} recorder
 * @property {number} keyframeOps
 * @property {number} keyframeSeconds
 * @typedef {{seq: number, ts: number, hash: string, offset: number, compressed: Uint8Array}} Keyframe
 * @typedef {object} Damage  where reading stopped early; everything before `offset` plays
 * @property {number} offset  byte offset of the frame (or the end of file) at fault
 * @property {string} reason
 * @property {number} ops  valid ops before it
 * @property {number} lastSeq  seq of the last valid op (startSeq if none)
 * @property {number} position  recording position (s) of the last valid op
 * @property {string} message  the whole report, as Python's str(Damage)
 */

/** A recording that cannot be read at all, or a record in it that does not apply. */
export class RecordingError extends Error {
  /** @param {string} message */
  constructor(message) {
    super(message);
    this.name = "RecordingError";
  }
}

/** Internal: reading stops at `offset` for `reason`. */
class Stop extends Error {
  /**
   * @param {number} offset
   * @param {string} reason
   */
  constructor(offset, reason) {
    super(reason);
    this.offset = offset;
    this.reason = reason;
  }
}

const CRC_TABLE = (() => {
  const table = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    table[n] = c >>> 0;
  }
  return table;
})();

/**
 * CRC-32 (zlib's), continuing from `crc`.
 * @param {Uint8Array} data
 * @param {number} [crc]
 */
export function crc32(data, crc = 0) {
  let c = ~crc >>> 0;
  for (let i = 0; i < data.length; i++) c = CRC_TABLE[(c ^ data[i]) & 255] ^ (c >>> 8);
  return ~c >>> 0;
}

/** @param {number} x */
const hex8 = (x) => `0x${x.toString(16).padStart(8, "0")}`;
/** @param {number} x */
const hex2 = (x) => `0x${x.toString(16).padStart(2, "0")}`;

/** @param {unknown} x @returns {x is Record<string, any>} */
const isMap = (x) => x !== null && typeof x === "object" && !Array.isArray(x) && !(x instanceof Uint8Array);

/** @param {unknown} x */
const isNumber = (x) => typeof x === "number" || typeof x === "bigint";

/**
 * A field of a decoded map, type-checked (the message follows replay/format.py's).
 * @param {Record<string, any>} obj
 * @param {string} name
 * @param {"int" | "number" | "str"} kind
 * @param {string} where
 */
function field(obj, name, kind, where) {
  let value = obj[name];
  if (typeof value === "bigint") value = Number(value);
  const ok = kind === "str" ? typeof value === "string" : kind === "int" ? Number.isInteger(value) : typeof value === "number";
  if (!ok) {
    const names = { int: "int", number: "int/float", str: "str" }[kind];
    throw new Error(`${where} field '${name}'=${String(value).slice(0, 40)} is not ${names}`);
  }
  return value;
}

/** @param {Uint8Array} payload @returns {Header} */
function parseHeader(payload) {
  const obj = decode(payload);
  if (!isMap(obj)) throw new Error(`header is not a map`);
  const version = field(obj, "v", "int", "header");
  if (version !== VERSION) throw new Error(`header says version ${version}; this reader reads ${VERSION}`);
  if (!isMap(obj.meta)) throw new Error(`header field 'meta' is not a map`);
  const header = {
    session: field(obj, "session", "str", "header"),
    created: field(obj, "created", "number", "header"),
    meta: obj.meta,
    t0: field(obj, "t0", "number", "header"),
    startSeq: field(obj, "start_seq", "int", "header"),
    recorder: field(obj, "recorder", "str", "header"),
    keyframeOps: field(obj, "keyframe_ops", "int", "header"),
    keyframeSeconds: field(obj, "keyframe_seconds", "number", "header"),
  };
  if (header.startSeq < 0) throw new Error(`header field 'start_seq'=${header.startSeq} is negative`);
  if (!Number.isFinite(header.t0)) throw new Error(`header field 't0'=${header.t0} is not finite`);
  return header;
}

/**
 * Walk the frames, checking each checksum; stop at the first problem.
 * @param {Uint8Array} data
 */
function scan(data) {
  const view = new DataView(data.buffer, data.byteOffset, data.byteLength);
  const end = data.length;
  /** @type {Header | null} */
  let header = null;
  /** @type {number[]} */
  const opFrames = [];
  /** @type {number[]} */
  const opEnds = [];
  /** @type {Keyframe[]} */
  const keyframes = [];
  /** @type {Map<string, Uint8Array>} */
  const models = new Map();
  /** @type {[string, number][]} */
  const modelOffsets = [];
  /** @type {any} */
  let index = null;
  let indexOffset = -1;
  /** @type {Stop | null} */
  let stop = null;
  let pos = PRELUDE_SIZE;
  let opsAllowed = false; // after the header, and after the start keyframe if there is one
  try {
    for (;;) {
      if (pos >= end) throw new Stop(end, "the file ends without an index (the recording was not closed)");
      if (end - pos < FRAME_SIZE) {
        throw new Stop(pos, `truncated: ${end - pos} of the ${FRAME_SIZE} frame-header bytes`);
      }
      const kind = data[pos];
      const length = view.getUint32(pos + 1, true);
      const stored = view.getUint32(pos + 5, true);
      const start = pos + FRAME_SIZE;
      const next = start + length;
      const name = KIND_NAMES[kind];
      const what = name !== undefined ? `${name} frame` : `frame of unknown kind ${hex2(kind)}`;
      if (next > end) throw new Stop(pos, `truncated ${what}: needs ${length} bytes, ${end - start} left`);
      const payload = data.subarray(start, next);
      const computed = crc32(payload, crc32(data.subarray(pos, pos + 5)));
      if (computed !== stored) {
        throw new Stop(pos, `${what} fails its checksum (stored ${hex8(stored)}, computed ${hex8(computed)})`);
      }
      if (kind === KIND_OP && opsAllowed) {
        opFrames.push(pos);
        opEnds.push(next);
        pos = next;
        continue;
      }
      const label = name ?? hex2(kind);
      if (header === null) {
        if (kind !== KIND_HEADER) throw new Stop(pos, `the first frame is a ${label} frame, not the header`);
        try {
          header = parseHeader(payload);
        } catch (err) {
          throw new Stop(pos, `header frame is malformed: ${message(err)}`);
        }
        opsAllowed = header.startSeq === 0;
      } else if (kind === KIND_OP) {
        throw new Stop(pos, "op frame before the start keyframe");
      } else if (kind === KIND_KEYFRAME) {
        keyframes.push(parseKeyframe(payload, pos, header.startSeq + opFrames.length));
        opsAllowed = true;
      } else if (kind === KIND_MODEL) {
        const [sha, lat] = parseModel(payload, pos);
        models.set(sha, lat);
        modelOffsets.push([sha, pos]);
      } else if (kind === KIND_INDEX) {
        try {
          index = decode(payload);
        } catch (err) {
          throw new Stop(pos, `index frame is malformed: ${message(err)}`);
        }
        indexOffset = pos;
        if (next !== end) throw new Stop(next, `${end - next} unexpected bytes after the index`);
        break;
      } else if (kind === KIND_HEADER) {
        throw new Stop(pos, "a second header frame");
      } else {
        throw new Stop(pos, `unknown frame kind ${label}`);
      }
      pos = next;
    }
  } catch (err) {
    if (!(err instanceof Stop)) throw err;
    stop = err;
  }
  return { header, opFrames, opEnds, keyframes, models, modelOffsets, index, indexOffset, stop };
}

/** @param {unknown} err */
const message = (err) => (err instanceof Error ? err.message : String(err));

/**
 * @param {Uint8Array} payload
 * @param {number} pos
 * @param {number} expected seq the keyframe must have (ops so far plus start_seq)
 * @returns {Keyframe}
 */
function parseKeyframe(payload, pos, expected) {
  let keyframe;
  try {
    const obj = decode(payload);
    if (!isMap(obj)) throw new Error("not a map");
    const seq = field(obj, "seq", "int", "keyframe");
    const ts = field(obj, "ts", "number", "keyframe");
    const hash = field(obj, "hash", "str", "keyframe");
    if (!(obj.scene instanceof Uint8Array)) throw new Error("keyframe field 'scene' is not bin");
    keyframe = { seq, ts, hash, offset: pos, compressed: obj.scene };
  } catch (err) {
    throw new Stop(pos, `keyframe frame is malformed: ${message(err)}`);
  }
  if (keyframe.seq !== expected) throw new Stop(pos, `keyframe says seq ${keyframe.seq} but follows seq ${expected}`);
  return keyframe;
}

/**
 * @param {Uint8Array} payload
 * @param {number} pos
 * @returns {[string, Uint8Array]}
 */
function parseModel(payload, pos) {
  let sha;
  let lat;
  try {
    const obj = decode(payload);
    sha = isMap(obj) ? field(obj, "sha256", "str", "model") : null;
    lat = isMap(obj) ? obj.lat : null;
    if (sha === null || !(lat instanceof Uint8Array)) throw new Error("a model frame is a map {sha256: str, lat: bin}");
  } catch (err) {
    throw new Stop(pos, `model frame is malformed: ${message(err)}`);
  }
  if (!SHA_RE.test(sha) || sha256Hex(lat) !== sha) {
    throw new Stop(pos, `model frame ${sha.slice(0, 16)}...: its bytes do not hash to its sha256`);
  }
  return [sha, lat];
}

/**
 * Little-endian f64 / u64 values of a bin field.
 * @param {Uint8Array} bytes
 * @param {"f64" | "u64"} type
 */
function numbers(bytes, type) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const out = new Float64Array(bytes.length / 8);
  for (let i = 0; i < out.length; i++) {
    out[i] = type === "f64" ? view.getFloat64(8 * i, true) : Number(view.getBigUint64(8 * i, true));
  }
  return out;
}

/**
 * Deep equality of decoded index entries (arrays of numbers and strings).
 * @param {any} a
 * @param {any} b
 * @returns {boolean}
 */
function same(a, b) {
  if (Array.isArray(a) && Array.isArray(b)) return a.length === b.length && a.every((x, i) => same(x, b[i]));
  return (typeof a === "bigint" ? Number(a) : a) === (typeof b === "bigint" ? Number(b) : b);
}

/**
 * The op timestamps from the index when it agrees with the frames; null if it does not.
 * @param {ReturnType<typeof scan>} s
 * @param {Header} header
 */
function indexTimes(s, header) {
  const index = s.index;
  if (!isMap(index)) return null;
  const n = s.opFrames.length;
  const opTs = index.op_ts;
  const offsets = index.op_offsets;
  if (Number(index.ops) !== n || !(opTs instanceof Uint8Array) || !(offsets instanceof Uint8Array)) return null;
  if (opTs.length !== 8 * n || offsets.length !== 8 * n) return null;
  if (!same(Array.from(numbers(offsets, "u64")), s.opFrames)) return null;
  if (!same(index.keyframes, s.keyframes.map((k) => [k.seq, k.ts, k.offset]))) return null;
  if (!same(index.models, s.modelOffsets)) return null;
  const first = header.startSeq + 1;
  if (n && (Number(index.first_seq) !== first || Number(index.last_seq) !== first + n - 1)) return null;
  return numbers(opTs, "f64");
}

/**
 * Op timestamps read from the records themselves (no usable index): each op must be a map
 * with the next seq and a finite, non-decreasing ts; reading stops at the first that is not.
 * @param {Uint8Array} data
 * @param {ReturnType<typeof scan>} s
 * @param {Header} header
 * @param {Stop | null} stop
 * @returns {[Float64Array, Stop | null]}
 */
function timesFromOps(data, s, header, stop) {
  /** @type {number[]} */
  const ts = [];
  let previous = -Infinity;
  let seq = header.startSeq;
  const cut = (/** @type {number} */ frame, /** @type {string} */ reason) => {
    s.keyframes = s.keyframes.filter((k) => k.offset < frame);
    return /** @type {[Float64Array, Stop]} */ ([Float64Array.from(ts), new Stop(frame, reason)]);
  };
  for (let i = 0; i < s.opFrames.length; i++) {
    const frame = s.opFrames[i];
    seq += 1;
    let record;
    try {
      record = decode(data.subarray(frame + FRAME_SIZE, s.opEnds[i]));
    } catch (err) {
      return cut(frame, `op frame is not msgpack: ${message(err)}`);
    }
    if (!isMap(record) || Number(record.seq) !== seq) {
      const got = isMap(record) ? record.seq : typeof record;
      return cut(frame, `op has seq ${got}, expected ${seq}`);
    }
    const value = typeof record.ts === "bigint" ? Number(record.ts) : record.ts;
    if (typeof value !== "number") return cut(frame, `op seq ${seq} has ts=${String(value).slice(0, 40)}, not a number`);
    if (!Number.isFinite(value) || value < previous) return cut(frame, `op seq ${seq} has ts=${value}, before the previous op`);
    ts.push(value);
    previous = value;
  }
  return [Float64Array.from(ts), stop];
}

/**
 * Parse a recording (untrusted input).
 * @param {Uint8Array} data the .lrec bytes
 * @returns {Recording}
 * @throws {RecordingError} when its beginning is unusable (prelude, header, start keyframe);
 *   later damage is reported in `recording.damage` and the rest plays
 */
export function readRecording(data) {
  if (!(data instanceof Uint8Array)) throw new RecordingError(`expected a Uint8Array, got ${typeof data}`);
  if (data.length < PRELUDE_SIZE) {
    throw new RecordingError(`file is ${data.length} bytes; a .lrec file starts with an ${PRELUDE_SIZE}-byte prelude`);
  }
  if (!MAGIC.every((b, i) => data[i] === b)) {
    throw new RecordingError(`not a .lrec file: it starts with ${JSON.stringify(String.fromCharCode(...data.subarray(0, 4)))}, not "LREC"`);
  }
  const view = new DataView(data.buffer, data.byteOffset, data.byteLength);
  const version = view.getUint16(4, true);
  if (version !== VERSION) throw new RecordingError(`byte 4: format version ${version}; this reader reads version ${VERSION}`);
  const flags = view.getUint16(6, true);
  if (flags !== 0) throw new RecordingError(`byte 6: reserved flags 0x${flags.toString(16).padStart(4, "0")} are set`);
  const s = scan(data);
  const header = s.header;
  if (header === null) {
    const stop = /** @type {Stop} */ (s.stop);
    throw new RecordingError(`byte ${stop.offset}: no usable header (${stop.reason})`);
  }
  if (header.startSeq && !s.keyframes.length) {
    const why = s.stop ? ` (${s.stop.reason} at byte ${s.stop.offset})` : "";
    throw new RecordingError(
      `the recording starts at seq ${header.startSeq} and its start keyframe is missing or damaged${why}`,
    );
  }
  const fromIndex = s.stop === null ? indexTimes(s, header) : null;
  /** @type {Float64Array} */
  let opTs;
  let stop = s.stop;
  if (fromIndex === null) {
    if (stop === null) stop = new Stop(s.indexOffset, "the index does not match the frames");
    [opTs, stop] = timesFromOps(data, s, header, stop);
  } else opTs = fromIndex;
  const n = opTs.length;
  /** @type {Damage | null} */
  let damage = null;
  if (stop !== null) {
    const lastSeq = header.startSeq + n;
    const position = n ? opTs[n - 1] - header.t0 : 0.0;
    damage = {
      offset: stop.offset,
      reason: stop.reason,
      ops: n,
      lastSeq,
      position,
      message:
        `recording stops at byte ${stop.offset}: ${stop.reason}; it plays ${n} ops, ` +
        `up to seq ${lastSeq} (${position.toFixed(3)} s)`,
    };
  }
  return new Recording(data, header, s.opFrames.slice(0, n), s.opEnds.slice(0, n), opTs, s.keyframes, s.models, damage);
}

/**
 * Inflate zlib (RFC 1950) bytes with the Compression Streams API, refusing more than `limit`.
 * @param {Uint8Array} compressed
 * @param {number} limit
 * @returns {Promise<Uint8Array>}
 * @throws {Error} when the data does not inflate (cut short, corrupt) or exceeds the limit
 */
export async function inflate(compressed, limit) {
  const stream = new Blob([/** @type {Uint8Array<ArrayBuffer>} */ (compressed)]).stream().pipeThrough(new DecompressionStream("deflate"));
  const reader = stream.getReader();
  /** @type {Uint8Array[]} */
  const chunks = [];
  let total = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    total += value.length;
    if (total > limit) {
      await reader.cancel();
      throw new Error(`the scene is over ${limit} bytes`);
    }
    chunks.push(value);
  }
  const out = new Uint8Array(total);
  let at = 0;
  for (const chunk of chunks) {
    out.set(chunk, at);
    at += chunk.length;
  }
  return out;
}

/**
 * A parsed recording, up to its first damage. Op `i` (0-based) has seq `startSeq + 1 + i` and
 * server timestamp `opTs[i]`; ops stay bytes and are decoded on use.
 */
export class Recording {
  /**
   * @param {Uint8Array} data
   * @param {Header} header
   * @param {number[]} opFrames
   * @param {number[]} opEnds
   * @param {Float64Array} opTs
   * @param {Keyframe[]} keyframes
   * @param {Map<string, Uint8Array>} models sha256 -> .lat bytes
   * @param {Damage | null} damage
   */
  constructor(data, header, opFrames, opEnds, opTs, keyframes, models, damage) {
    this.data = data;
    this.header = header;
    this.opStarts = Float64Array.from(opFrames, (f) => f + FRAME_SIZE);
    this.opEnds = Float64Array.from(opEnds);
    this.opTs = opTs;
    this.keyframes = keyframes;
    this.models = models;
    this.damage = damage;
    this.size = data.length;
    /** @type {Map<number, Uint8Array>} keyframe offset -> checked canonical scene bytes */
    this.sceneCache = new Map();
    this.keyframesDecoded = 0;
  }

  get nOps() {
    return this.opTs.length;
  }

  get startSeq() {
    return this.header.startSeq;
  }

  /** Seq of the last op (startSeq when there are none). */
  get lastSeq() {
    return this.header.startSeq + this.nOps;
  }

  get t0() {
    return this.header.t0;
  }

  /** Recording position (s) of the last op; 0 without ops. */
  get duration() {
    return this.nOps ? this.opTs[this.nOps - 1] - this.header.t0 : 0.0;
  }

  /**
   * Op `i` decoded (a record map, docs/protocol.md section 4.1).
   * @param {number} i
   * @throws {RecordingError} when it is not a map with the expected seq
   */
  op(i) {
    const start = this.opStarts[i];
    const expected = this.header.startSeq + 1 + i;
    let record;
    try {
      record = decode(this.data.subarray(start, this.opEnds[i]));
    } catch (err) {
      throw new RecordingError(`op seq ${expected} (byte ${start}) is not msgpack: ${message(err)}`);
    }
    if (!isMap(record) || record.seq !== expected) {
      const got = isMap(record) ? record.seq : typeof record;
      throw new RecordingError(`op at byte ${start} has seq ${got}, expected ${expected}`);
    }
    return record;
  }

  /**
   * The scene of a keyframe: inflated and hash-checked once (cached), a fresh mutable Scene on
   * every call.
   * @param {Keyframe} keyframe
   * @returns {Promise<Scene>}
   * @throws {RecordingError}
   */
  async keyframeScene(keyframe) {
    const where = `keyframe seq ${keyframe.seq} (byte ${keyframe.offset})`;
    let canonical = this.sceneCache.get(keyframe.offset);
    if (canonical) {
      this.sceneCache.delete(keyframe.offset); // most recently used last
    } else {
      try {
        canonical = await inflate(keyframe.compressed, MAX_SCENE_BYTES);
      } catch (err) {
        throw new RecordingError(`${where}: the scene does not decompress: ${message(err)}`);
      }
      const digest = sha256Hex(canonical);
      if (digest !== keyframe.hash) throw new RecordingError(`${where}: the scene hashes to ${digest}, not ${keyframe.hash}`);
      this.keyframesDecoded += 1;
    }
    this.sceneCache.set(keyframe.offset, canonical);
    if (this.sceneCache.size > KEYFRAME_CACHE) this.sceneCache.delete(/** @type {number} */ (this.sceneCache.keys().next().value));
    try {
      return sceneFromWire(decode(canonical));
    } catch (err) {
      throw new RecordingError(`${where}: the scene is malformed: ${message(err)}`);
    }
  }

  /**
   * The last keyframe at or before `seq` (null if there is none).
   * @param {number} seq
   */
  keyframeBefore(seq) {
    let best = null;
    let lo = 0;
    let hi = this.keyframes.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.keyframes[mid].seq <= seq) {
        best = this.keyframes[mid];
        lo = mid + 1;
      } else hi = mid;
    }
    return best;
  }
}

/**
 * Recording position (s) a transport shows at server time `now`: the raw timeline position
 * (docs/protocol.md section 6.4) clamped to [0, duration], or wrapped when it loops
 * (replay/player.py transport_position).
 * @param {Scene["playback"]} playback
 * @param {number} now
 * @param {number} duration
 */
export function transportPosition(playback, now, duration) {
  if (duration <= 0) return 0.0;
  const [playing, position, rate, anchor] = now >= playback.current[3] || playback.previous === null ? playback.current : playback.previous;
  const raw = playing ? position + rate * Math.max(0, now - anchor) : position;
  if (playback.loop) return Math.max(0, raw) % duration;
  return Math.min(Math.max(raw, 0), duration);
}

/**
 * A scene that moves through a Recording: the state at position p is the scene after every op
 * with `ts <= t0 + p`, reached from the nearest keyframe at or before it (or from the current
 * state when that is closer) by applying the records with the scene port's `applyOp`, so its
 * hash equals the Python Player's (and the live session's) at the same seq.
 *
 * Build with `Player.open(recording)`. `moveTo` and `seek` are asynchronous (a keyframe is
 * inflated on the way) and serialised: while one runs, a newer target replaces the pending one.
 */
export class Player {
  /**
   * @param {Recording} recording
   * @param {Scene} base the scene at startSeq
   */
  constructor(recording, base) {
    this.recording = recording;
    /** Position (s) at which each op takes effect. */
    this.rel = recording.opTs.map((t) => t - recording.t0);
    this.duration = this.rel.length ? this.rel[this.rel.length - 1] : 0.0;
    this.index = 0;
    this.scene = base;
    this.opsApplied = 0;
    this.seeks = 0;
    this.lastSeekMs = 0;
    /** @type {number | null} target waiting for the running move */
    this.wanted = null;
    /** @type {Promise<boolean> | null} */
    this.running = null;
  }

  /**
   * A player at the start of a recording.
   * @param {Recording} recording
   */
  static async open(recording) {
    const base = recording.startSeq === 0 ? emptyScene() : await recording.keyframeScene(recording.keyframes[0]);
    return new Player(recording, base);
  }

  get nOps() {
    return this.rel.length;
  }

  /** Seq of the scene (the recorded session's seq of the last applied op). */
  get seq() {
    return this.recording.startSeq + this.index;
  }

  sceneHash() {
    return sceneHash(this.scene);
  }

  /**
   * Number of ops in effect at a position (s): those with position <= p.
   * @param {number} position
   */
  targetIndex(position) {
    let lo = 0;
    let hi = this.rel.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.rel[mid] <= position) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  /**
   * Go to a recording position (s; clamped to [0, duration]).
   * @param {number} position
   * @returns {Promise<Scene>}
   */
  async seek(position) {
    if (!Number.isFinite(position) || position < 0) throw new RangeError(`position=${position} must be finite and >= 0`);
    await this.moveTo(this.targetIndex(Math.min(position, this.duration)));
    return this.scene;
  }

  /**
   * Bring the scene to `index` ops applied. Resolves true when the scene changed. Calls made
   * while a move runs coalesce: the last target wins.
   * @param {number} index 0..nOps
   * @returns {Promise<boolean>}
   */
  moveTo(index) {
    if (!Number.isInteger(index) || index < 0 || index > this.nOps) {
      return Promise.reject(new RangeError(`index=${index} is outside 0..${this.nOps}`));
    }
    this.wanted = index;
    if (this.running) return this.running;
    const run = async () => {
      await null; // `running` is set before the loop can finish
      let changed = false;
      try {
        while (this.wanted !== null) {
          const target = this.wanted;
          this.wanted = null;
          if (target !== this.index) {
            await this.goto(target);
            changed = true;
          }
        }
      } finally {
        this.running = null;
        this.wanted = null;
      }
      return changed;
    };
    this.running = run();
    return this.running;
  }

  /**
   * Apply ops [start, stop) to `scene` in place.
   * @param {Scene} scene
   * @param {number} start
   * @param {number} stop
   * @param {boolean} live the scene is the player's: advance `index` op by op
   */
  applyRange(scene, start, stop, live) {
    for (let i = start; i < stop; i++) {
      const record = this.recording.op(i);
      try {
        applyOp(scene, record);
      } catch (err) {
        if (err instanceof OpRejected) throw new RecordingError(`recorded op seq ${record.seq} does not apply: ${err.message}`);
        throw err;
      }
      this.opsApplied += 1;
      if (live) this.index = i + 1;
    }
  }

  /** @param {number} index */
  async goto(index) {
    const current = this.index;
    if (current < index && index <= current + INCREMENTAL_OPS) {
      this.applyRange(this.scene, current, index, true);
      return;
    }
    const started = performance.now();
    const keyframe = this.recording.keyframeBefore(this.recording.startSeq + index);
    const baseIndex = keyframe === null ? -1 : keyframe.seq - this.recording.startSeq;
    if (current <= index && current >= baseIndex) {
      this.applyRange(this.scene, current, index, true);
    } else {
      // Built aside and committed at the end: a record that fails leaves the state as it was.
      const scene = keyframe === null ? emptyScene() : await this.recording.keyframeScene(keyframe);
      const start = keyframe === null ? 0 : baseIndex;
      this.applyRange(scene, start, index, false);
      this.scene = scene;
      this.index = index;
    }
    this.seeks += 1;
    this.lastSeekMs = performance.now() - started;
  }
}
