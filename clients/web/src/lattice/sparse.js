// Compressed sparse row matrices on typed arrays: just what the rounding stencil needs.
//
// Every matrix keeps its column indices sorted within each row with duplicates summed, like
// scipy's canonical CSR form, so products and row selections are deterministic.

/**
 * @typedef {object} Csr
 * @property {number} nRows
 * @property {number} nCols
 * @property {Int32Array} indptr  (nRows + 1) start of each row in indices/data
 * @property {Int32Array} indices (nnz) column of each stored value, sorted within a row
 * @property {Float64Array} data  (nnz) stored values
 */

/** Growable COO triplet list; `toCsr` sums duplicates. */
export class CooBuilder {
  /**
   * @param {number} nRows
   * @param {number} nCols
   * @param {number} [capacity]
   */
  constructor(nRows, nCols, capacity = 1024) {
    this.nRows = nRows;
    this.nCols = nCols;
    this.length = 0;
    this.rows = new Int32Array(capacity);
    this.cols = new Int32Array(capacity);
    this.vals = new Float64Array(capacity);
  }

  /**
   * Append one entry (zeros are kept until `toCsr`, as scipy keeps explicit entries).
   * @param {number} row
   * @param {number} col
   * @param {number} val
   */
  push(row, col, val) {
    if (this.length === this.rows.length) this.#grow();
    const k = this.length++;
    this.rows[k] = row;
    this.cols[k] = col;
    this.vals[k] = val;
  }

  #grow() {
    const cap = this.rows.length * 2;
    const rows = new Int32Array(cap);
    const cols = new Int32Array(cap);
    const vals = new Float64Array(cap);
    rows.set(this.rows);
    cols.set(this.cols);
    vals.set(this.vals);
    this.rows = rows;
    this.cols = cols;
    this.vals = vals;
  }

  /** @returns {Csr} */
  toCsr() {
    const { nRows, nCols, length } = this;
    const count = new Int32Array(nRows + 1);
    for (let k = 0; k < length; k++) count[this.rows[k] + 1]++;
    for (let r = 0; r < nRows; r++) count[r + 1] += count[r];
    const fill = count.slice(0, nRows);
    const cols = new Int32Array(length);
    const vals = new Float64Array(length);
    for (let k = 0; k < length; k++) {
      const at = fill[this.rows[k]]++;
      cols[at] = this.cols[k];
      vals[at] = this.vals[k];
    }
    return compress(nRows, nCols, count, cols, vals);
  }
}

/**
 * Sort each row by column and sum duplicates (rows given unsorted in indptr/cols/vals).
 * @param {number} nRows
 * @param {number} nCols
 * @param {Int32Array} indptr
 * @param {Int32Array} cols
 * @param {Float64Array} vals
 * @returns {Csr}
 */
function compress(nRows, nCols, indptr, cols, vals) {
  const outPtr = new Int32Array(nRows + 1);
  const outCols = new Int32Array(cols.length);
  const outVals = new Float64Array(cols.length);
  const acc = new Float64Array(nCols);
  const seen = new Int32Array(nCols).fill(-1);
  let rowCols = new Int32Array(64);
  let nnz = 0;
  for (let r = 0; r < nRows; r++) {
    let m = 0;
    for (let k = indptr[r]; k < indptr[r + 1]; k++) {
      const c = cols[k];
      if (seen[c] !== r) {
        seen[c] = r;
        acc[c] = 0;
        if (m === rowCols.length) rowCols = grown(rowCols);
        rowCols[m++] = c;
      }
      acc[c] += vals[k];
    }
    sortPrefix(rowCols, m);
    for (let k = 0; k < m; k++) {
      outCols[nnz] = rowCols[k];
      outVals[nnz++] = acc[rowCols[k]];
    }
    outPtr[r + 1] = nnz;
  }
  return {
    nRows,
    nCols,
    indptr: outPtr,
    indices: outCols.slice(0, nnz),
    data: outVals.slice(0, nnz),
  };
}

/**
 * Sort a[0..m) in place. Stencil rows hold a few dozen columns at most, where insertion sort
 * beats a subarray's sort (an object and a runtime call per row); longer rows take that.
 * @param {Int32Array} a
 * @param {number} m
 */
function sortPrefix(a, m) {
  if (m > 32) {
    a.subarray(0, m).sort();
    return;
  }
  for (let i = 1; i < m; i++) {
    const x = a[i];
    let j = i - 1;
    while (j >= 0 && a[j] > x) {
      a[j + 1] = a[j];
      j--;
    }
    a[j + 1] = x;
  }
}

/** @param {Int32Array} a */
function grown(a) {
  const b = new Int32Array(a.length * 2);
  b.set(a);
  return b;
}

/**
 * A @ B (Gustavson's row-by-row product with a dense accumulator).
 * @param {Csr} A
 * @param {Csr} B
 * @returns {Csr}
 */
export function multiply(A, B) {
  if (A.nCols !== B.nRows) {
    throw new RangeError(`multiply: shapes (${A.nRows}, ${A.nCols}) @ (${B.nRows}, ${B.nCols})`);
  }
  const nCols = B.nCols;
  const acc = new Float64Array(nCols);
  const seen = new Int32Array(nCols).fill(-1);
  let rowCols = new Int32Array(64);
  let cap = Math.max(16, A.indices.length * 2);
  let outCols = new Int32Array(cap);
  let outVals = new Float64Array(cap);
  const outPtr = new Int32Array(A.nRows + 1);
  let nnz = 0;
  for (let r = 0; r < A.nRows; r++) {
    let m = 0;
    for (let ka = A.indptr[r]; ka < A.indptr[r + 1]; ka++) {
      const a = A.data[ka];
      const j = A.indices[ka];
      for (let kb = B.indptr[j]; kb < B.indptr[j + 1]; kb++) {
        const c = B.indices[kb];
        if (seen[c] !== r) {
          seen[c] = r;
          acc[c] = 0;
          if (m === rowCols.length) rowCols = grown(rowCols);
          rowCols[m++] = c;
        }
        acc[c] += a * B.data[kb];
      }
    }
    if (nnz + m > cap) {
      cap = Math.max(cap * 2, nnz + m);
      const c2 = new Int32Array(cap);
      const v2 = new Float64Array(cap);
      c2.set(outCols.subarray(0, nnz));
      v2.set(outVals.subarray(0, nnz));
      outCols = c2;
      outVals = v2;
    }
    sortPrefix(rowCols, m);
    for (let k = 0; k < m; k++) {
      outCols[nnz] = rowCols[k];
      outVals[nnz++] = acc[rowCols[k]];
    }
    outPtr[r + 1] = nnz;
  }
  return {
    nRows: A.nRows,
    nCols,
    indptr: outPtr,
    indices: outCols.slice(0, nnz),
    data: outVals.slice(0, nnz),
  };
}

/**
 * Rows `rows` of A, in that order (repeats allowed).
 * @param {Csr} A
 * @param {ArrayLike<number>} rows
 * @returns {Csr}
 */
export function selectRows(A, rows) {
  const indptr = new Int32Array(rows.length + 1);
  for (let i = 0; i < rows.length; i++) {
    indptr[i + 1] = indptr[i] + A.indptr[rows[i] + 1] - A.indptr[rows[i]];
  }
  const indices = new Int32Array(indptr[rows.length]);
  const data = new Float64Array(indptr[rows.length]);
  for (let i = 0; i < rows.length; i++) {
    const a = A.indptr[rows[i]];
    const b = A.indptr[rows[i] + 1];
    indices.set(A.indices.subarray(a, b), indptr[i]);
    data.set(A.data.subarray(a, b), indptr[i]);
  }
  return { nRows: rows.length, nCols: A.nCols, indptr, indices, data };
}

/**
 * A with the rows where `drop` is set emptied (same shape): for rows computed elsewhere.
 * @param {Csr} A
 * @param {Uint8Array} drop (nRows)
 * @returns {Csr}
 */
export function emptyRows(A, drop) {
  const indptr = new Int32Array(A.nRows + 1);
  for (let r = 0; r < A.nRows; r++) {
    indptr[r + 1] = indptr[r] + (drop[r] ? 0 : A.indptr[r + 1] - A.indptr[r]);
  }
  const indices = new Int32Array(indptr[A.nRows]);
  const data = new Float64Array(indptr[A.nRows]);
  for (let r = 0; r < A.nRows; r++) {
    if (drop[r]) continue;
    indices.set(A.indices.subarray(A.indptr[r], A.indptr[r + 1]), indptr[r]);
    data.set(A.data.subarray(A.indptr[r], A.indptr[r + 1]), indptr[r]);
  }
  return { nRows: A.nRows, nCols: A.nCols, indptr, indices, data };
}

/**
 * [A; B] stacked vertically (same column count).
 * @param {Csr} A
 * @param {Csr} B
 * @returns {Csr}
 */
export function vstack(A, B) {
  const nnzA = A.indices.length;
  const indptr = new Int32Array(A.nRows + B.nRows + 1);
  indptr.set(A.indptr);
  for (let r = 1; r <= B.nRows; r++) indptr[A.nRows + r] = nnzA + B.indptr[r];
  const indices = new Int32Array(nnzA + B.indices.length);
  indices.set(A.indices);
  indices.set(B.indices, nnzA);
  const data = new Float64Array(nnzA + B.data.length);
  data.set(A.data);
  data.set(B.data, nnzA);
  return { nRows: A.nRows + B.nRows, nCols: A.nCols, indptr, indices, data };
}

/**
 * out = A @ X for X of shape (nCols, 3) stored row-major.
 * @param {Csr} A
 * @param {Float64Array} X (3 nCols)
 * @param {Float64Array} [out] (3 nRows), allocated when omitted
 * @returns {Float64Array}
 */
export function multiplyPoints(A, X, out = new Float64Array(3 * A.nRows)) {
  const { indptr, indices, data } = A;
  for (let r = 0; r < A.nRows; r++) {
    let x = 0;
    let y = 0;
    let z = 0;
    for (let k = indptr[r], end = indptr[r + 1]; k < end; k++) {
      const w = data[k];
      const c = 3 * indices[k];
      x += w * X[c];
      y += w * X[c + 1];
      z += w * X[c + 2];
    }
    out[3 * r] = x;
    out[3 * r + 1] = y;
    out[3 * r + 2] = z;
  }
  return out;
}
