// The codec's single error type and its hard limits: a port of lattice_core/codec/errors.py.

// Hard limits a decoder enforces before allocating anything (docs/format.md, "Limits").
export const MAX_VERTICES = 2_000_000;
export const MAX_FACES = 4_000_000;
export const MAX_FACE_SIZE = 255;
export const MAX_CORNERS = 12_000_000;
export const MAX_UNITS_BYTES = 16;
export const MAX_METADATA_ENTRIES = 64;
export const MAX_METADATA_KEY_BYTES = 64;
export const MAX_METADATA_VALUE_BYTES = 1024;

/** A .lat stream is malformed, truncated, corrupted or over a limit. */
export class CodecError extends Error {
  /**
   * @param {number} offset byte offset in the stream where the problem was found
   * @param {string} field name of the field being read (as in docs/format.md)
   * @param {string} reason what is wrong, with the offending value
   */
  constructor(offset, field, reason) {
    super(`offset ${offset}: field '${field}': ${reason}`);
    this.name = "CodecError";
    this.offset = offset;
    this.field = field;
    this.reason = reason;
  }
}
