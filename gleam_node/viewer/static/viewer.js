// gleam node viewer: reads /ws (per map a JSON header, then float16 faces (6, R, R, 3) in the OpenGL
// cube-map order and orientation) and draws the environment, a mirror ball and a diffuse ball lit
// by the map and its SH9, the main light, the coverage and live charts. Reconnects by itself.
import * as THREE from "./three.module.min.js";

// ---------------------------------------------------------------------------------- float16
const HALF_TO_FLOAT = (() => {
  const lut = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, m = h & 0x3ff;
    lut[h] = e === 0 ? s * m * 2 ** -24 : e === 31 ? (m ? NaN : s * Infinity) : s * (1 + m / 1024) * 2 ** (e - 15);
  }
  return lut;
})();
const HALF_ONE = 0x3c00;

// Map frame <-> three.js world (y up). "target": the marker's frame, z up; world = (x, z, -y).
function worldToMapMatrix(frame) {
  const m = new THREE.Matrix3();
  if (frame === "y_up") return m.identity();
  // map = (x_w, -z_w, y_w)
  return m.set(1, 0, 0, 0, 0, -1, 0, 1, 0);
}
function mapToTarget(d, frame) { return frame === "y_up" ? [d[0], -d[2], d[1]] : d; }

// ---------------------------------------------------------------------------------- three.js
const canvas = document.getElementById("gl");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.outputColorSpace = THREE.LinearSRGBColorSpace;  // the shaders below encode sRGB themselves
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(42, 1, 0.1, 200);
const orbit = { azimuth: 0.0, elevation: 0.18, distance: 6.0 };

const common = {
  env: { value: null },
  worldToMap: { value: worldToMapMatrix("target") },
  exposure: { value: 1.0 },
};
const VERT = `
varying vec3 vWorldPos; varying vec3 vNormal;
void main() {
  vec4 wp = modelMatrix * vec4(position, 1.0);
  vWorldPos = wp.xyz; vNormal = normalize(mat3(modelMatrix) * normal);
  gl_Position = projectionMatrix * viewMatrix * wp;
}`;
const SRGB = `
vec3 toSRGB(vec3 c) {
  c = clamp(c, 0.0, 1.0);
  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}`;
const skyMat = new THREE.ShaderMaterial({
  uniforms: common, vertexShader: VERT, side: THREE.BackSide, depthWrite: false,
  fragmentShader: `uniform samplerCube env; uniform mat3 worldToMap; uniform float exposure;
varying vec3 vWorldPos; varying vec3 vNormal; ${SRGB}
void main() { vec3 d = normalize(vWorldPos - cameraPosition);
  gl_FragColor = vec4(toSRGB(0.6 * exposure * textureCube(env, worldToMap * d).rgb), 1.0); }`,
});
const mirrorMat = new THREE.ShaderMaterial({
  uniforms: common, vertexShader: VERT,
  fragmentShader: `uniform samplerCube env; uniform mat3 worldToMap; uniform float exposure;
varying vec3 vWorldPos; varying vec3 vNormal; ${SRGB}
void main() { vec3 i = normalize(vWorldPos - cameraPosition); vec3 r = reflect(i, normalize(vNormal));
  gl_FragColor = vec4(toSRGB(exposure * textureCube(env, worldToMap * r).rgb), 1.0); }`,
});
const shUniform = { value: Array.from({ length: 9 }, () => new THREE.Vector3()) };
const diffuseMat = new THREE.ShaderMaterial({
  uniforms: { ...common, sh: shUniform, albedo: { value: 0.8 } }, vertexShader: VERT,
  // Ramamoorthi & Hanrahan 2001, eq. 13; a white diffuse surface reflects E / pi.
  fragmentShader: `uniform mat3 worldToMap; uniform float exposure; uniform vec3 sh[9]; uniform float albedo;
varying vec3 vWorldPos; varying vec3 vNormal; ${SRGB}
void main() { vec3 n = normalize(worldToMap * normalize(vNormal)); float x = n.x, y = n.y, z = n.z;
  const float c1 = 0.429043, c2 = 0.511664, c3 = 0.743125, c4 = 0.886227, c5 = 0.247708;
  vec3 e = c1 * sh[8] * (x * x - y * y) + c3 * sh[6] * z * z + c4 * sh[0] - c5 * sh[6]
    + 2.0 * c1 * (sh[4] * x * y + sh[7] * x * z + sh[5] * y * z) + 2.0 * c2 * (sh[3] * x + sh[1] * y + sh[2] * z);
  gl_FragColor = vec4(toSRGB(exposure * albedo * max(e, vec3(0.0)) / 3.14159265), 1.0); }`,
});
const sky = new THREE.Mesh(new THREE.SphereGeometry(50, 48, 24), skyMat);
sky.renderOrder = -1;
const ballGeom = new THREE.SphereGeometry(1, 96, 48);
const mirror = new THREE.Mesh(ballGeom, mirrorMat);
mirror.position.set(-1.25, 0, 0);
const diffuse = new THREE.Mesh(ballGeom, diffuseMat);
diffuse.position.set(1.25, 0, 0);
const arrow = new THREE.ArrowHelper(new THREE.Vector3(0, 1, 0), new THREE.Vector3(0, 0, 0), 1.7, 0xff4fd8, 0.35, 0.18);
arrow.traverse((o) => { if (o.material) { o.material.depthTest = false; o.renderOrder = 2; } });
scene.add(sky, mirror, diffuse, arrow);
sky.visible = mirror.visible = diffuse.visible = arrow.visible = false;  // until the first map

let cube = null, cubeSize = 0;
function cubeTexture(r) {
  if (cube && cubeSize === r) return cube;
  if (cube) cube.dispose();
  const faces = [];
  for (let i = 0; i < 6; i++) {
    const t = new THREE.DataTexture(new Uint16Array(r * r * 4), r, r, THREE.RGBAFormat, THREE.HalfFloatType);
    faces.push(t);
  }
  cube = new THREE.CubeTexture(faces, THREE.CubeReflectionMapping, THREE.ClampToEdgeWrapping, THREE.ClampToEdgeWrapping,
    THREE.LinearFilter, THREE.LinearFilter, THREE.RGBAFormat, THREE.HalfFloatType);
  cube.generateMipmaps = false;
  cube.flipY = false;  // row 0 of a face is t = -1 (OpenGL's first row): upload as is
  cubeSize = r;
  common.env.value = cube;
  return cube;
}

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
  }
  camera.aspect = w / Math.max(1, h);
  camera.updateProjectionMatrix();
}
function render() {
  resize();
  const { azimuth, elevation, distance } = orbit;
  camera.position.set(distance * Math.cos(elevation) * Math.sin(azimuth), distance * Math.sin(elevation),
    distance * Math.cos(elevation) * Math.cos(azimuth));
  camera.lookAt(0, 0, 0);
  sky.position.copy(camera.position);
  renderer.render(scene, camera);
}
window.addEventListener("resize", render);
let drag = null;
canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY }; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  orbit.azimuth -= (e.clientX - drag.x) * 0.008;
  orbit.elevation = Math.max(-1.4, Math.min(1.4, orbit.elevation + (e.clientY - drag.y) * 0.008));
  drag = { x: e.clientX, y: e.clientY };
  requestAnimationFrame(render);
});

// ---------------------------------------------------------------------------------- panorama
const pano = document.getElementById("pano");
const pctx = pano.getContext("2d");
const panoImage = pctx.createImageData(pano.width, pano.height);
let panoIndex = null, panoKey = "";
// Texel index (face * R * R + row * R + col) of every panorama pixel: docs/outputs.md's equirect layout in
// the target frame (row 0 up = +z, +x at the centre column), looked up by the OpenGL table.
function panoLookup(r, frame) {
  const key = `${r}/${frame}`;
  if (key === panoKey) return panoIndex;
  const W = pano.width, H = pano.height, idx = new Int32Array(W * H);
  for (let i = 0; i < H; i++) {
    const th = Math.PI * (i + 0.5) / H;
    for (let j = 0; j < W; j++) {
      const ph = Math.PI - 2 * Math.PI * (j + 0.5) / W;
      let x = Math.sin(th) * Math.cos(ph), y = Math.sin(th) * Math.sin(ph), z = Math.cos(th);
      if (frame === "y_up") [x, y, z] = [x, z, -y];
      const ax = Math.abs(x), ay = Math.abs(y), az = Math.abs(z);
      let f, s, t;
      if (ax >= ay && ax >= az) { f = x > 0 ? 0 : 1; s = (x > 0 ? -z : z) / ax; t = -y / ax; }
      else if (ay >= az) { f = y > 0 ? 2 : 3; s = x / ay; t = (y > 0 ? z : -z) / ay; }
      else { f = z > 0 ? 4 : 5; s = (z > 0 ? x : -x) / az; t = -y / az; }
      const col = Math.min(r - 1, Math.floor((s + 1) / 2 * r)), row = Math.min(r - 1, Math.floor((t + 1) / 2 * r));
      idx[i * W + j] = (f * r + row) * r + col;
    }
  }
  panoKey = key; panoIndex = idx;
  return idx;
}
function srgb8(v) {
  v = Math.min(1, Math.max(0, v));
  return Math.round(255 * (v <= 0.0031308 ? 12.92 * v : 1.055 * v ** (1 / 2.4) - 0.055));
}
function drawPanorama(header, halves, mask, exposure, clipped) {
  const r = header.face_size, idx = panoLookup(r, header.frame), px = panoImage.data, W = pano.width;
  const showFilled = document.getElementById("showcov").checked;
  for (let p = 0; p < idx.length; p++) {
    const k = idx[p];
    let cr = srgb8(HALF_TO_FLOAT[halves[3 * k]] * exposure), cg = srgb8(HALF_TO_FLOAT[halves[3 * k + 1]] * exposure),
      cb = srgb8(HALF_TO_FLOAT[halves[3 * k + 2]] * exposure);
    if (showFilled && !mask[k]) {
      const i = Math.floor(p / W), j = p % W;
      if ((i + j) % 6 < 2) { cr = cg = cb = 70; } else { cr *= 0.35; cg *= 0.35; cb *= 0.35; }
    }
    if (clipped && clipped[k]) {  // clipped in every exposure: a lower bound, striped the other way
      const i = Math.floor(p / W), j = p % W;
      if ((i - j + 600) % 4 < 2) { cr = 255; cg = 110; cb = 0; }
    }
    px[4 * p] = cr; px[4 * p + 1] = cg; px[4 * p + 2] = cb; px[4 * p + 3] = 255;
  }
  pctx.putImageData(panoImage, 0, 0);
  const [x, y, z] = mapToTarget(header.light.direction, header.frame);
  const th = Math.acos(Math.max(-1, Math.min(1, z))), ph = Math.atan2(y, x);
  const j = ((Math.PI - ph) / (2 * Math.PI)) * W, i = th / Math.PI * pano.height;
  pctx.strokeStyle = "#ff4fd8"; pctx.lineWidth = 2;
  pctx.beginPath(); pctx.arc(((j % W) + W) % W, i, 9, 0, 2 * Math.PI); pctx.stroke();
}
function unpackMask(b64, n) {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0)), out = new Uint8Array(n);
  for (let k = 0; k < n; k++) out[k] = (bytes[k >> 3] >> (7 - (k & 7))) & 1;
  return out;
}

// ---------------------------------------------------------------------------------- charts
const WINDOW_S = 60;
class Chart {
  constructor(id, title, unit, series) {
    this.canvas = document.getElementById(id); this.ctx = this.canvas.getContext("2d");
    this.title = title; this.unit = unit; this.series = series; this.points = []; this.reference = null;
  }
  clear() { this.points = []; }
  push(t, values) {
    this.points.push([t, values]);
    while (this.points.length && this.points[0][0] < t - WINDOW_S) this.points.shift();
  }
  draw() {
    const { ctx, canvas } = this, W = canvas.width, H = canvas.height, top = 16, bottom = H - 4;
    ctx.clearRect(0, 0, W, H);
    const pts = this.points, tNow = pts.length ? pts[pts.length - 1][0] : 0;
    let max = this.reference || 0;
    for (const [, v] of pts) for (const x of v) if (x != null && isFinite(x)) max = Math.max(max, x);
    max = max > 0 ? max * 1.15 : 1;
    const X = (t) => W - 44 - (tNow - t) / WINDOW_S * (W - 52), Y = (v) => bottom - v / max * (bottom - top);
    ctx.font = "11px system-ui, sans-serif"; ctx.fillStyle = "#9aa4b1";
    ctx.fillText(this.title, 6, 11);
    ctx.textAlign = "right"; ctx.fillText(`${fmt(max)} ${this.unit}`, W - 2, top + 4); ctx.fillText("0", W - 2, bottom);
    ctx.textAlign = "left";
    if (this.reference) {
      ctx.strokeStyle = "#555"; ctx.setLineDash([4, 3]); ctx.beginPath();
      ctx.moveTo(X(tNow - WINDOW_S), Y(this.reference)); ctx.lineTo(X(tNow), Y(this.reference)); ctx.stroke(); ctx.setLineDash([]);
    }
    let legendX = 140;
    this.series.forEach(([name, colour], s) => {
      ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.beginPath();
      let pen = false;
      for (const [t, v] of pts) {
        if (v[s] == null || !isFinite(v[s])) { pen = false; continue; }
        if (pen) ctx.lineTo(X(t), Y(v[s])); else ctx.moveTo(X(t), Y(v[s]));
        pen = true;
      }
      ctx.stroke();
      const last = pts.length ? pts[pts.length - 1][1][s] : null;
      ctx.fillStyle = colour; ctx.fillText(`${name} ${last == null ? "–" : fmt(last)}`, legendX, 11);
      legendX += 100;
    });
  }
}
function fmt(v) { if (Number.isInteger(v) && Math.abs(v) < 1e4) return String(v); return Math.abs(v) >= 1e6 ? (v / 1e6).toFixed(1) + "M" : Math.abs(v) >= 1e4 ? (v / 1e3).toFixed(0) + "k" : Math.abs(v) >= 100 ? v.toFixed(0) : v.toFixed(1); }
const charts = {
  interval: new Chart("c-interval", "update interval", "ms", [["achieved", "#ffd479"]]),
  samples: new Chart("c-samples", "samples per map", "", [["sampled", "#7fc8ff"], ["sent", "#9ef0b4"], ["in map", "#ff9f7f"]]),
  bytes: new Chart("c-bytes", "link", "B/s", [["up", "#9ef0b4"], ["down", "#7fc8ff"]]),
  peers: new Chart("c-peers", "peers", "", [["peers", "#d3a4ff"]]),
  ages: new Chart("c-ages", "sample ages in the map", "ms", [["newest", "#9ef0b4"], ["oldest", "#ff9f7f"]]),
};
let counters = [];  // recent (wall time s, bytes sent, bytes received) for the link rate
function linkRates(st) {
  const t = st.wall_time_s;
  if (counters.length && (st.bytes_sent < counters[counters.length - 1][1] || st.bytes_received < counters[counters.length - 1][2])) counters = [];
  counters.push([t, st.bytes_sent, st.bytes_received]);
  while (counters.length > 2 && counters[1][0] <= t - 1.0) counters.shift();
  const [t0, s0, r0] = counters[0];
  return t - t0 > 0.05 ? [(st.bytes_sent - s0) / (t - t0), (st.bytes_received - r0) / (t - t0)] : [null, null];
}
function updateCharts(h) {
  const st = h.stats || {}, t = st.wall_time_s || Date.now() / 1000;
  charts.interval.reference = st.update_interval_target_ms || null;
  if (h.trigger === "own") charts.interval.push(t, [st.update_interval_ms]);
  if (h.trigger === "own") charts.samples.push(t, [st.sampled, st.sent, st.samples_in_map]);
  charts.bytes.push(t, linkRates(st));
  charts.peers.push(t, [(st.peers || []).length]);
  charts.ages.push(t, [st.newest_sample_age_ms, st.oldest_sample_age_ms]);
  for (const c of Object.values(charts)) c.draw();
}

// ---------------------------------------------------------------------------------- the stream
const state = window.gleamViewer = {
  updates: 0, connects: 0, header: null, hello: null, lastMapAt: 0,
  mirrorRect() { return screenCircle(mirror); }, diffuseRect() { return screenCircle(diffuse); },
};
function screenCircle(mesh) {
  const rect = canvas.getBoundingClientRect(), c = mesh.position.clone().project(camera);
  const up = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 1);
  const e = mesh.position.clone().addScaledVector(up, 1).project(camera);
  const x = rect.left + (c.x + 1) / 2 * rect.width, y = rect.top + (1 - c.y) / 2 * rect.height;
  const r = Math.hypot((e.x - c.x) / 2 * rect.width, (e.y - c.y) / 2 * rect.height);
  return { x, y, r };
}
const evInput = document.getElementById("ev");
let lastPayload = null, lastMask = null, lastClipped = null;
const num = (v, d) => (v === null || v === undefined ? "–" : v.toFixed(d));
const pct = (v) => (v === null || v === undefined ? "–" : `${(100 * v).toFixed(0)}%`);
evInput.addEventListener("input", () => {
  document.getElementById("evtext").textContent = `${evInput.value} EV`;
  if (state.header) { applyExposure(state.header); render(); drawPanorama(state.header, lastPayload, lastMask, common.exposure.value, lastClipped); }
});
function applyExposure(h) { common.exposure.value = (h.exposure || 1) * 2 ** Number(evInput.value); }

function applyMap(h, buffer) {
  const r = h.face_size, n = 6 * r * r;
  if (buffer.byteLength !== n * 6) { console.warn(`map payload ${buffer.byteLength} B, expected ${n * 6}`); return; }
  const halves = new Uint16Array(buffer);  // little-endian: every browser platform is
  const tex = cubeTexture(r);
  for (let f = 0; f < 6; f++) {
    const dst = tex.image[f].image.data, base = f * r * r * 3;
    for (let k = 0; k < r * r; k++) {
      dst[4 * k] = halves[base + 3 * k]; dst[4 * k + 1] = halves[base + 3 * k + 1]; dst[4 * k + 2] = halves[base + 3 * k + 2];
      dst[4 * k + 3] = HALF_ONE;
    }
  }
  tex.needsUpdate = true;
  common.worldToMap.value = worldToMapMatrix(h.frame);
  h.sh9.forEach((c, i) => shUniform.value[i].set(c[0], c[1], c[2]));
  const d = mapToTarget(h.light.direction, h.frame);  // world = (x, z, -y) of the target frame
  arrow.setDirection(new THREE.Vector3(d[0], d[2], -d[1]).normalize());
  applyExposure(h);
  sky.visible = mirror.visible = diffuse.visible = arrow.visible = true;
  render();
  lastPayload = halves; lastMask = unpackMask(h.coverage.mask, n);
  lastClipped = h.clipped && h.clipped.texels ? unpackMask(h.clipped.mask, n) : null;
  drawPanorama(h, halves, lastMask, common.exposure.value, lastClipped);
  document.getElementById("covtext").textContent = `measured ${(100 * h.coverage.measured_fraction).toFixed(1)}% of the sphere` +
    (h.clipped && h.clipped.texels ? ` · ${h.clipped.texels} texels clipped` +
      (h.light.lower_bound ? " (the main light is a lower bound)" : "") : "");
  const q = h.quality;  // synthetic cameras: how far the map is from the scene's truth
  document.getElementById("errtext").textContent = q ? `vs truth: light ${num(q.dominant_light_error_deg, 1)}° · ` +
    `SH9 ${pct(q.sh9_irradiance_relative_error)} · bands ${pct(q.sh9_band_power_max_error)} · ` +
    `bright 2% ×${num(q.bright_energy_share_ratio, 2)} · PSNR(log) ${num(q.psnr_log_db, 1)} dB` : "";
  document.getElementById("mapinfo").textContent =
    `map #${h.sequence} · ${new Date(h.time_s * 1000).toISOString().slice(11, 23)} · R=${r} · ${h.sample_count} samples · ` +
    `nodes ${(h.stats.nodes_in_map || []).join(", ") || "–"} · ${h.trigger}`;
  updateCharts(h);
  state.header = h; state.updates += 1; state.lastMapAt = performance.now();
}

let retryMs = 500, pendingHeader = null;
function setConn(up, text) {
  const el = document.getElementById("conn");
  el.className = `conn ${up ? "up" : "down"}`; el.textContent = text;
}
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { retryMs = 500; state.connects += 1; setConn(true, "live"); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const msg = JSON.parse(ev.data);
      if (msg.type === "hello") {
        if (state.hello && state.hello.started_unix_s !== msg.started_unix_s) { for (const c of Object.values(charts)) c.clear(); counters = []; }
        state.hello = msg;
        document.getElementById("node").textContent = `node ${msg.node_id} · ${msg.policy}`;
        document.title = `gleam · ${msg.node_id}`;
      } else if (msg.type === "map") pendingHeader = msg;
    } else if (pendingHeader) {
      const h = pendingHeader; pendingHeader = null;
      applyMap(h, ev.data);
    }
  };
  ws.onclose = () => {
    pendingHeader = null;
    setConn(false, `reconnecting in ${(retryMs / 1000).toFixed(1)} s`);
    setTimeout(connect, retryMs);
    retryMs = Math.min(4000, retryMs * 2);
  };
}
render();
connect();
