// The .lat decoder (docs/format.md), a port of lattice_core/codec/ module for module:
// errors.js, header.js, rangecoder.js, connectivity.js, geometry.js and lat.js. decodeLattice
// is the entry point; every decoding failure is a CodecError.

export {
  CodecError,
  MAX_CORNERS,
  MAX_FACES,
  MAX_FACE_SIZE,
  MAX_METADATA_ENTRIES,
  MAX_METADATA_KEY_BYTES,
  MAX_METADATA_VALUE_BYTES,
  MAX_UNITS_BYTES,
  MAX_VERTICES,
} from "./errors.js";
export { MAGIC, VERSION, decodeLattice } from "./lat.js";
