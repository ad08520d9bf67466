// Build the conference view into dist/: one minified ES module of our code (plus the three.js
// controls and @msgpack/msgpack it uses: one request instead of msgpack's fifteen modules),
// the page and its stylesheet. three.js itself stays a separate file that the server serves
// from node_modules (/vendor/three), so the page needs no import map (an inline script, which
// the Content-Security-Policy forbids).
//
//   node build.mjs          writes dist/ and dist/build.json (sizes: ours vs. bundled vendor)

import { copyFile, mkdir, rm, writeFile } from "node:fs/promises";
import { dirname, join, relative } from "node:path";
import { fileURLToPath } from "node:url";
import { gzipSync } from "node:zlib";

import * as esbuild from "esbuild";

const root = dirname(fileURLToPath(import.meta.url));
const dist = join(root, "dist");

/** Bare imports served as their own files by the server (session/web.py). */
const VENDOR = {
  three: "/vendor/three/three.module.js",
};

/** @type {esbuild.Plugin} */
const vendorUrls = {
  name: "vendor-urls",
  setup(build) {
    build.onResolve({ filter: /^three$/ }, (args) => ({
      path: VENDOR[/** @type {keyof typeof VENDOR} */ (args.path)],
      external: true,
    }));
  },
};

await rm(dist, { recursive: true, force: true });
await mkdir(dist, { recursive: true });
const result = await esbuild.build({
  entryPoints: [join(root, "src/app/main.js")],
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  legalComments: "none",
  metafile: true,
  outfile: join(dist, "app.js"),
  plugins: [vendorUrls],
  logLevel: "warning",
});
await copyFile(join(root, "src/app/index.html"), join(dist, "index.html"));
await copyFile(join(root, "src/app/app.css"), join(dist, "app.css"));

// Size accounting: bytes each input contributes to the minified bundle.
const output = result.metafile.outputs[relative(process.cwd(), join(dist, "app.js"))] ??
  Object.values(result.metafile.outputs)[0];
let own = 0;
let vendor = 0;
for (const [path, info] of Object.entries(output.inputs)) {
  if (path.includes("node_modules")) vendor += info.bytesInOutput;
  else own += info.bytesInOutput;
}
// Our code alone, as its own minified module (every three.js import external), and gzipped.
const alone = await esbuild.build({
  entryPoints: [join(root, "src/app/main.js")],
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  legalComments: "none",
  write: false,
  outfile: join(dist, "own.js"),
  plugins: [{
    name: "all-vendor-external",
    setup(build) {
      build.onResolve({ filter: /^(three|@msgpack\/msgpack)($|\/)/ }, (args) => ({ path: args.path, external: true }));
    },
  }],
});
const ownCode = alone.outputFiles[0].contents;
const sizes = {
  bundle_bytes: output.bytes,
  own_bytes: own,
  own_module_bytes: ownCode.length,
  own_gzip_bytes: gzipSync(ownCode, { level: 9 }).length,
  vendor_bytes: vendor,
};
await writeFile(join(dist, "build.json"), JSON.stringify(sizes, null, 1) + "\n");
console.log(
  `dist/app.js ${output.bytes} bytes: our code ${own} (${sizes.own_gzip_bytes} gzipped), ` +
    `bundled three.js controls and @msgpack/msgpack ${vendor}`,
);
