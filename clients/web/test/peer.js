// The peer of the delivery table (bench/web.py): the same models as Draco-compressed glTF in a
// minimal three.js page, GLTFLoader and DRACOLoader with the decoder that ships in the three
// package. ?models=a.glb,b.glb; window.peerCompleteAt is the time of its first frame that shows
// every model (ms since navigation start), as latticeApp.state().completeAt is the view's.

import * as THREE from "three";
import { DRACOLoader } from "three/addons/loaders/DRACOLoader.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const canvas = /** @type {HTMLCanvasElement} */ (document.getElementById("view"));
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.setSize(canvas.clientWidth || 1, canvas.clientHeight || 1, false);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x20242b);
const camera = new THREE.PerspectiveCamera(40, (canvas.clientWidth || 1) / (canvas.clientHeight || 1), 0.001, 1e3);
camera.up.set(0, 0, 1);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 1.6));
const key = new THREE.DirectionalLight(0xffffff, 1.8);
key.position.set(0.4, -0.3, 1);
camera.add(key);
scene.add(camera);

const draco = new DRACOLoader().setDecoderPath("/draco/");
const loader = new GLTFLoader().setDRACOLoader(draco);
const urls = (new URLSearchParams(location.search).get("models") ?? "").split(",").filter(Boolean);
const models = await Promise.all(urls.map((url) => loader.loadAsync(url)));
for (const model of models) scene.add(model.scene);
const box = new THREE.Box3().setFromObject(scene);
const centre = box.getCenter(new THREE.Vector3());
const distance = box.getSize(new THREE.Vector3()).length() / 2 / Math.sin(THREE.MathUtils.degToRad(20));
camera.position.copy(centre).add(new THREE.Vector3(0, -distance, 0.35 * distance));
camera.lookAt(centre);
requestAnimationFrame(() => {
  renderer.render(scene, camera);
  /** @type {any} */ (window).peerCompleteAt = performance.now();
});
