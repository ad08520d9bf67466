// Build the delivery table's peer page (peer.html, peer.js) into a folder as build.mjs builds
// the view: bundled and minified by esbuild (three.js tree-shaken), a content-hashed name, gzip
// and brotli siblings; with the Draco decoder of the three package beside it (draco/).
//
//   node test/build-peer.mjs OUT

import { copyFile, mkdir, readFile, readdir, writeFile } from "node:fs/promises";
import { basename, dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { brotliCompressSync, constants, gzipSync } from "node:zlib";

import * as esbuild from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const out = process.argv[2];
if (!out) throw new Error("usage: node test/build-peer.mjs OUT");
await mkdir(join(out, "draco"), { recursive: true });
const result = await esbuild.build({
  entryPoints: { peer: join(here, "peer.js") },
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  legalComments: "none",
  metafile: true,
  outdir: out,
  entryNames: "[name]-[hash]",
  logLevel: "warning",
});
const script = basename(Object.keys(/** @type {esbuild.Metafile} */ (result.metafile).outputs)[0]);
const html = (await readFile(join(here, "peer.html"), "utf8")).replace('src="peer.js"', `src="/${script}"`);
await writeFile(join(out, "peer.html"), html);
const decoder = join(here, "..", "node_modules", "three", "examples", "jsm", "libs", "draco");
/** @type {string[]} */
const files = ["peer.html", script];
for (const name of await readdir(decoder)) {
  if (!/\.(js|wasm)$/.test(name)) continue;
  await copyFile(join(decoder, name), join(out, "draco", name));
  files.push(`draco/${name}`);
}
for (const name of files) {
  const data = await readFile(join(out, name));
  await writeFile(join(out, `${name}.gz`), gzipSync(data, { level: 9 }));
  const params = { [constants.BROTLI_PARAM_QUALITY]: 11, [constants.BROTLI_PARAM_SIZE_HINT]: data.length };
  await writeFile(join(out, `${name}.br`), brotliCompressSync(data, { params }));
}
console.log(JSON.stringify({ script, files }));
