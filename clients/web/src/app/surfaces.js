// The models of the shown scene as surfaces in the view: each model's bytes come once (inline on
// the socket, fetched, or from the recording in a replay session), the model worker decodes and
// rounds them (preparer.js), and each node is built, rebuilt (its weights changed) or
// warm-updated (its lattice moved) from the result.

import { createLatticeMesh } from "../lattice/mesh.js";
import { buildStencil } from "../lattice/rounding.js";
import { LatticeSurface } from "../lattice/surface.js";
import { userMessage } from "./errors.js";
import { DEFAULT_UNITS, modelUnits } from "./measure.js";
import { toast } from "./ui.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Scene} Scene
 * @typedef {import("./scene.js").SceneNode} SceneNode
 * @typedef {import("../lattice/rounding.js").RoundingStencil} RoundingStencil
 * @typedef {import("./prepare.js").FirstTessellation} FirstTessellation
 * @typedef {object} Model
 * @property {import("../lattice/mesh.js").LatticeMesh} base  the model as decoded
 * @property {RoundingStencil} stencil  of its own weights
 * @property {FirstTessellation["plan"]} plan  of the first tessellation number
 * @property {FirstTessellation | null} first  its render arrays, for the first node that shows
 *   the model unedited (then null)
 * @typedef {{model: string, weights: string, vertices: string, surface: LatticeSurface | null, build: number}} Entry
 */

const STENCIL_CACHE = 32; // stencils of custom weight sets kept (a few MB at most)

/**
 * Overrides of a node as a comparable key.
 * @param {Map<number, any>} map
 */
const keyOf = (map) => JSON.stringify([...map].sort((a, b) => a[0] - b[0]));

export class Surfaces {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, Promise<Model>>} */
    this.models = new Map();
    /** @type {Map<string, Entry>} */
    this.entries = new Map();
    /** @type {Map<string, RoundingStencil>} model|weights -> stencil */
    this.stencils = new Map();
    /** @type {Map<string, string>} model -> its length unit, once decoded */
    this.units = new Map();
    this.builds = 0;
  }

  /** Nodes whose geometry is being built. */
  get building() {
    return [...this.entries.values()].filter((e) => !e.surface).length;
  }

  /**
   * Views for the nodes of a scene: new ones built, removed ones dropped, changed ones updated.
   * @param {Scene} scene
   */
  show(scene) {
    const viewer = this.app.viewer;
    for (const id of this.entries.keys()) {
      if (!scene.nodes.has(id)) {
        this.entries.delete(id);
        viewer.removeNode(id);
        this.app.detail.request();
      }
    }
    for (const id of scene.nodes.keys()) this.ensure(id);
  }

  /**
   * The length unit of a shown node's model (millimetres until its model is decoded).
   * @param {string} node
   */
  unitsOf(node) {
    const model = this.app.shown?.nodes.get(node)?.model;
    return (model && this.units.get(model)) || DEFAULT_UNITS;
  }

  /**
   * A model, decoded, with its rounding stencil and its first tessellation; its bytes must hash
   * to its name (prepare.js checks).
   * @param {string} sha
   */
  load(sha) {
    let model = this.models.get(sha);
    if (!model) {
      model = this.app.preparer.prepare(sha, () => this.bytes(sha)).then((prepared) => {
        this.units.set(sha, modelUnits(prepared.decoded));
        return { base: prepared.decoded, stencil: prepared.stencil, plan: prepared.first.plan, first: prepared.first };
      });
      model.catch(() => this.models.delete(sha)); // retry on the next scene change
      this.models.set(sha, model);
    }
    return model;
  }

  /**
   * A model's .lat bytes: from the recording in a replay session, else from the models the
   * server sent inline, else fetched (GET /api/models/{sha}).
   * @param {string} sha
   * @returns {Promise<Uint8Array>}
   */
  async bytes(sha) {
    const embedded = this.app.replay?.player?.recording.models.get(sha);
    if (embedded) return embedded;
    const inline = await this.app.conn.inlineModel(sha);
    if (inline) return inline;
    const r = await fetch(`/api/models/${sha}`, this.app.auth);
    if (!r.ok) throw new Error(`model ${sha.slice(0, 8)}: HTTP ${r.status}`);
    return new Uint8Array(await r.arrayBuffer());
  }

  /**
   * Create, rebuild (weights changed) or warm-update (vertices moved) a node's surface.
   * @param {string} id
   */
  ensure(id) {
    const app = this.app;
    const node = /** @type {SceneNode} */ (app.shown?.nodes.get(id));
    const weights = keyOf(node.vertexWeights) + keyOf(node.edgeWeights);
    const vertices = keyOf(node.vertices);
    const entry = this.entries.get(id);
    if (entry && entry.model === node.model && entry.weights === weights) {
      if (entry.vertices !== vertices && entry.surface) {
        entry.vertices = vertices;
        this.load(node.model).then((model) => {
          entry.surface?.setVertices(positions(model, node));
          const view = app.viewer.nodes.get(id);
          if (view) app.viewer.refresh(view);
          app.requestRefresh();
        });
      }
      return;
    }
    const build = ++this.builds;
    /** @type {Entry} */
    const fresh = { model: node.model, weights, vertices, surface: null, build };
    this.entries.set(id, fresh);
    this.load(node.model)
      // One build per task: the page stays responsive, and a build superseded meanwhile (a
      // replay scrubbed on) is skipped before it starts.
      .then((model) => new Promise((resolve) => window.setTimeout(() => resolve(model), 0)))
      .then((/** @type {Model} */ model) => {
        if (this.entries.get(id)?.build !== build) return; // superseded meanwhile
        const current = app.shown?.nodes.get(id);
        if (!current) return; // gone meanwhile (a replay moved on)
        const custom = current.vertexWeights.size > 0 || current.edgeWeights.size > 0;
        const mesh = createLatticeMesh({
          vertices: positions(model, current),
          offsets: model.base.topology.offsets,
          indices: model.base.topology.indices,
          topology: model.base.topology,
          vertexWeights: withOverrides(model.base.vertexWeights, current.vertexWeights),
          edgeWeights: withOverrides(model.base.edgeWeights, current.edgeWeights),
        });
        const surface = new LatticeSurface(mesh, custom ? this.stencil(node.model, weights, mesh) : model.stencil);
        fresh.surface = surface;
        fresh.vertices = keyOf(current.vertices);
        /** @type {FirstTessellation | null} */
        let first = null;
        if (!custom) {
          surface.plans.set(model.plan.n, model.plan); // plans depend on the stencil only
          if (current.vertices.size === 0) [first, model.first] = [model.first, null];
        }
        app.viewer.addNode(id, surface, first);
        if (!app.viewer.framed) { // unless a presenter's camera was taken (follow.js)
          app.updateMatrices();
          app.viewer.frameAll();
        }
        app.requestRefresh();
        app.detail.showTriangles();
        app.detail.request();
      })
      .catch((err) => toast(`${userMessage("model")} ${err.message ?? err}`));
  }

  /**
   * The rounding stencil of a model with custom weights, kept for the last few weight sets
   * (a replay scrubbed back and forth meets the same ones again).
   * @param {string} sha
   * @param {string} weights key of the node's weight overrides
   * @param {ReturnType<typeof createLatticeMesh>} mesh
   */
  stencil(sha, weights, mesh) {
    const key = `${sha}|${weights}`;
    let stencil = this.stencils.get(key);
    if (stencil) this.stencils.delete(key);
    else stencil = buildStencil(mesh);
    this.stencils.set(key, stencil);
    if (this.stencils.size > STENCIL_CACHE) this.stencils.delete(/** @type {string} */ (this.stencils.keys().next().value));
    return stencil;
  }
}

/**
 * The model's control vertices with the node's lattice edits.
 * @param {Model} model
 * @param {SceneNode} node
 */
function positions(model, node) {
  const X = model.base.vertices.slice();
  for (const [i, p] of node.vertices) X.set(p, 3 * i);
  return X;
}

/**
 * Base weights with a node's overrides.
 * @param {Float64Array} base
 * @param {Map<number, number>} overrides
 */
function withOverrides(base, overrides) {
  const out = base.slice();
  for (const [i, w] of overrides) out[i] = w;
  return out;
}
