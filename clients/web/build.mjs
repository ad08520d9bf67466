// Build the conference view into dist/: our code and the parts of three.js and @msgpack/msgpack
// it uses, bundled and minified by esbuild (three.js tree-shaken through its module entry), with
// content-hashed file names so the server may let browsers keep them forever, and every file
// precompressed (gzip and brotli siblings, which aiohttp's FileResponse serves as they are).
//
//   dist/index.html (+ .gz, .br)          the page, naming the hashed files (no inline script:
//                                         the Content-Security-Policy forbids it)
//   dist/app/NAME-HASH.{js,css} (+ .gz, .br)
//                                         boot.js (opens the socket and starts the model worker
//                                         at once), worker.js, main.js (the view) and the chunks
//                                         it imports, chunks loaded later (the replay reader, the
//                                         gizmo), app.css
//   dist/build.json                       the files served and their sizes (session/web.py,
//                                         bench/web.py)
//
//   node build.mjs

import { mkdir, readFile, rm, writeFile } from "node:fs/promises";
import { basename, dirname, join, relative } from "node:path";
import { fileURLToPath } from "node:url";
import { brotliCompressSync, constants, gzipSync } from "node:zlib";

import * as esbuild from "esbuild";

const root = dirname(fileURLToPath(import.meta.url));
const dist = join(root, "dist");
const out = join(dist, "app");
const src = join(root, "src", "app");
/** URL prefix of the built files (session/web.py serves dist/app there). */
const PREFIX = "/app/";

await rm(dist, { recursive: true, force: true });
await mkdir(out, { recursive: true });
/** @type {esbuild.BuildOptions} */
const common = {
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  legalComments: "none",
  metafile: true,
  outdir: out,
  entryNames: "[name]-[hash]",
  chunkNames: "[name]-[hash]",
  logLevel: "warning",
};
// The model worker first: the others name its hashed file (LATTICE_WORKER). A classic script,
// since it imports nothing at run time.
const workerBuild = await esbuild.build({ ...common, entryPoints: { worker: join(src, "worker.js") }, format: "iife" });
const workerName = basename(Object.keys(/** @type {esbuild.Metafile} */ (workerBuild.metafile).outputs)[0]);
const define = { LATTICE_WORKER: JSON.stringify(PREFIX + workerName) };
// boot.js on its own: a build that shared modules with main.js would move them into a chunk
// both import, and boot.js would wait for it.
const bootBuild = await esbuild.build({ ...common, entryPoints: { boot: join(src, "boot.js") }, define });
// The view: chunks for what it imports later (import()), the stylesheet beside it.
const mainBuild = await esbuild.build({
  ...common,
  entryPoints: { main: join(src, "main.js"), app: join(src, "app.css") },
  splitting: true,
  define,
});
/** @type {{outputs: esbuild.Metafile["outputs"]}} */
const metafile = {
  outputs: Object.assign(
    {},
    ...[workerBuild, bootBuild, mainBuild].map((b) => /** @type {esbuild.Metafile} */ (b.metafile).outputs),
  ),
};

/** @type {Record<string, string>} entry name -> served file name */
const entries = {};
/** @type {Record<string, {bytes: number, own: number, vendor: number}>} */
const outputs = {};
for (const [path, info] of Object.entries(metafile.outputs)) {
  const name = basename(path);
  let own = 0;
  let vendor = 0;
  for (const [input, used] of Object.entries(info.inputs)) {
    if (input.includes("node_modules")) vendor += used.bytesInOutput;
    else own += used.bytesInOutput;
  }
  outputs[name] = { bytes: info.bytes, own, vendor };
  if (info.entryPoint) entries[basename(info.entryPoint).replace(/\.(js|css)$/, "")] = name;
}
if (!entries.boot || !entries.main || !entries.app || !entries.worker) throw new Error(`entries missing: ${JSON.stringify(entries)}`);
// Chunks main.js imports statically: preloaded by the page, so that they do not wait for it.
const mainInfo = Object.entries(metafile.outputs).find(([path]) => basename(path) === entries.main)?.[1];
const preload = (mainInfo?.imports ?? []).filter((i) => i.kind === "import-statement").map((i) => basename(i.path));

// The page: the hashed names in place of the source's, and the whitespace between tags gone.
const template = await readFile(join(src, "index.html"), "utf8");
const html = template
  .replace('href="app.css"', `href="${PREFIX}${entries.app}"`)
  .replace('src="boot.js"', `src="${PREFIX}${entries.boot}"`)
  .replace('src="main.js"', `src="${PREFIX}${entries.main}"`)
  .replace("</head>", preload.map((name) => `<link rel="modulepreload" href="${PREFIX}${name}">`).join("") + "</head>")
  .replace(/>\s+</g, "><");
for (const name of ["boot", "main", "app"]) {
  if (!html.includes(PREFIX + entries[name])) throw new Error(`index.html does not name ${name}`);
}
await writeFile(join(dist, "index.html"), html);

/**
 * Write path.gz and path.br beside path; returns their sizes.
 * @param {string} path
 */
async function precompress(path) {
  const data = await readFile(path);
  const gz = gzipSync(data, { level: 9 });
  const br = brotliCompressSync(data, {
    params: { [constants.BROTLI_PARAM_QUALITY]: 11, [constants.BROTLI_PARAM_SIZE_HINT]: data.length },
  });
  await writeFile(`${path}.gz`, gz);
  await writeFile(`${path}.br`, br);
  return { bytes: data.length, gzip: gz.length, brotli: br.length };
}

/** @type {Record<string, {bytes: number, own: number, vendor: number, gzip: number, brotli: number}>} */
const files = {};
for (const name of Object.keys(outputs)) files[name] = { ...outputs[name], ...(await precompress(join(out, name))) };
const page = await precompress(join(dist, "index.html"));
const build = { prefix: PREFIX, entries, preload, files, page };
await writeFile(join(dist, "build.json"), JSON.stringify(build, null, 1) + "\n");

const kb = (/** @type {number} */ n) => `${(n / 1024).toFixed(1)} KB`;
for (const [name, f] of Object.entries(files)) {
  console.log(
    `${relative(root, join(out, name))}: ${kb(f.bytes)} (ours ${kb(f.own)}, three.js and msgpack ${kb(f.vendor)}), ` +
      `gzip ${kb(f.gzip)}, brotli ${kb(f.brotli)}`,
  );
}
console.log(`dist/index.html: ${page.bytes} B, brotli ${page.brotli} B`);
