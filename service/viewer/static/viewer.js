// suction-grasp viewer: plain JS + canvas, no build step, nothing fetched from elsewhere.
// Requests go to this service's own /v1/predict and /v1/score (multipart: the depth file
// as uploaded, the options as the "request" part). The API key lives in this page only.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  depth: null,          // {blob, name}
  meta: null,           // {intrinsics, camera_to_base, scale}
  predict: null,        // /v1/predict answer
  scene: null,          // scene summary of /v1/score
  heat: [],             // [{u, v, value}]
  cursor: null,         // [u, v] of the point scored last
  scored: null,         // PointScore of the cursor
  view: { yaw: -0.6, pitch: 0.9, zoom: 1.0 },
};
const HEAT_POINTS = 256;

function setStatus(text, isError) {
  const el = $("status");
  el.textContent = text;
  el.classList.toggle("error", Boolean(isError));
}

function headers() {
  const key = $("api-key").value.trim();
  return key ? { "X-API-Key": key } : {};
}

function numberOrNull(id) {
  const v = $(id).value.trim();
  return v === "" ? null : Number(v);
}

function intrinsics() {
  const k = {};
  for (const f of ["fx", "fy", "cx", "cy", "width", "height"]) {
    const v = numberOrNull(f);
    if (v === null || !Number.isFinite(v)) throw new Error(`intrinsics: ${f} is missing`);
    k[f] = v;
  }
  return k;
}

function baseOptions() {
  const opts = { intrinsics: intrinsics() };
  if (state.meta && state.meta.camera_to_base) opts.camera_to_base = state.meta.camera_to_base;
  const cup = numberOrNull("cup-radius");
  if (cup !== null) opts.cup_radius = cup;
  return opts;
}

async function post(path, options) {
  if (!state.depth) throw new Error("no depth image: pick an example or upload one");
  const form = new FormData();
  form.append("depth", state.depth.blob, state.depth.name);
  form.append("request", JSON.stringify(options));
  form.append("scale", String(numberOrNull("scale") || 0.001));
  const response = await fetch(path, { method: "POST", body: form, headers: headers() });
  const body = await response.json().catch(() => ({}));
  if (!response.ok) {
    const msg = body.error ? `${body.error.code}: ${body.error.message}` : response.statusText;
    throw new Error(`${response.status} ${msg}`);
  }
  return body;
}

// ------------------------------------------------------------------ inputs

function numbersIn(text) {
  return (text.match(/[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?/g) || []).map(Number);
}

function parseIntrinsicsText(text) {
  // CameraInfo YAML (ROS 1 "K:" / ROS 2 "k:" / camera_calibration "camera_matrix: data:")
  // or a plain K text: 9 numbers, row-major.
  const out = {};
  const w = text.match(/(?:^|\n)\s*(?:image_)?width\s*:\s*(\d+)/);
  const h = text.match(/(?:^|\n)\s*(?:image_)?height\s*:\s*(\d+)/);
  if (w) out.width = Number(w[1]);
  if (h) out.height = Number(h[1]);
  let k = null;
  const block = text.match(/(?:^|\n)\s*(?:K|k|camera_matrix)\s*:([\s\S]*?\])/);
  if (block) k = numbersIn(block[1]).slice(-9);
  else if (!/:/.test(text)) k = numbersIn(text).slice(0, 9);
  if (!k || k.length !== 9) throw new Error("intrinsics file: no 3x3 K found");
  Object.assign(out, { fx: k[0], fy: k[4], cx: k[2], cy: k[5] });
  return out;
}

function parseExtrinsicsText(text) {
  const values = numbersIn(text);
  if (values.length < 16) throw new Error("extrinsics file: 16 numbers (a 4x4 matrix) needed");
  const m = values.slice(values.length - 16);
  return [0, 1, 2, 3].map((r) => m.slice(4 * r, 4 * r + 4));
}

async function imageSize(blob) {
  const bytes = new Uint8Array(await blob.slice(0, 256).arrayBuffer());
  if (bytes[0] === 0x89 && bytes[1] === 0x50) {  // PNG: IHDR width, height (big-endian)
    const dv = new DataView(bytes.buffer);
    return { width: dv.getUint32(16), height: dv.getUint32(20) };
  }
  if (bytes[0] === 0x93 && bytes[1] === 0x4e) {  // NPY: the header's shape
    const header = new TextDecoder().decode(bytes);
    const m = header.match(/'shape':\s*\((\d+),\s*(\d+)\)/);
    if (m) return { width: Number(m[2]), height: Number(m[1]) };
  }
  return null;  // TIFF: from the intrinsics
}

function fillIntrinsics(k) {
  for (const f of ["fx", "fy", "cx", "cy", "width", "height"]) {
    if (k[f] !== undefined) $(f).value = k[f];
  }
}

async function useDepth(blob, name) {
  state.depth = { blob, name };
  const size = await imageSize(blob);
  if (size) fillIntrinsics(size);
}

async function loadExamples() {
  try {
    const index = await (await fetch("/viewer/static/examples/index.json")).json();
    for (const item of index) {
      const opt = document.createElement("option");
      opt.value = item.meta;
      opt.textContent = item.name;
      $("example").appendChild(opt);
    }
    if (index.length) $("example").value = index[0].meta;
  } catch (err) {
    setStatus(`examples not available: ${err.message}`, true);
  }
}

async function useExample() {
  const metaName = $("example").value;
  if (!metaName) return;
  const meta = await (await fetch(`/viewer/static/examples/${metaName}`)).json();
  const blob = await (await fetch(`/viewer/static/examples/${meta.depth}`)).blob();
  state.meta = { camera_to_base: meta.camera_to_base };
  $("scale").value = meta.scale;
  await useDepth(blob, meta.depth);
  fillIntrinsics(meta.intrinsics);
  setStatus(`example "${meta.name}" loaded`);
  await run();
}

// ------------------------------------------------------------------ requests

async function run() {
  try {
    setStatus("asking for grasps…");
    const opts = baseOptions();
    const predictOpts = { ...opts, top_k: numberOrNull("top-k") || 10 };
    const policy = $("policy").value;
    if (policy) predictOpts.policy = policy;
    const sep = numberOrNull("min-separation");
    if (sep !== null) predictOpts.min_separation = sep;
    const k = opts.intrinsics;
    const [predicted, scored] = await Promise.all([
      post("/v1/predict", predictOpts),
      post("/v1/score", { ...opts, include_scene: true,
                          points: [{ pixel: [Math.floor(k.width / 2), Math.floor(k.height / 2)] }] }),
    ]);
    state.predict = predicted;
    state.scene = scored.scene;
    state.heat = [];
    renderAll();
    setStatus(`${predicted.grasps.length} grasps (${predicted.policy || "?"} policy, model ` +
              `${predicted.model.name} ${predicted.model.version})`);
    await heatMap();
  } catch (err) {
    setStatus(err.message, true);
  }
}

async function heatMap() {
  // Per-point scores of up to HEAT_POINTS pixels spread over the scene's instances.
  const scene = state.scene;
  if (!scene) return;
  const g = scene.grid;
  const cells = [];
  for (let i = 0; i < g.labels.length; i++) if (g.labels[i] >= 0) cells.push(i);
  if (!cells.length) return;
  const step = Math.max(1, Math.ceil(cells.length / HEAT_POINTS));
  const picks = cells.filter((_, j) => j % step === 0).slice(0, HEAT_POINTS);
  const points = picks.map((i) => ({ pixel: [(i % g.width) * g.stride,
                                            Math.floor(i / g.width) * g.stride] }));
  const body = await post("/v1/score", { ...baseOptions(), points });
  state.heat = body.scores.filter((s) => s.valid).map((s) => ({
    u: s.pixel[0], v: s.pixel[1], value: s.score !== null ? s.score : s.quality,
    learned: s.score !== null }));
  state.heatStep = step * g.stride;
  drawDepth();
}

async function scorePixel(u, v) {
  state.cursor = [u, v];
  drawDepth();
  try {
    const body = await post("/v1/score", { ...baseOptions(), points: [{ pixel: [u, v] }] });
    state.scored = body.scores[0];
    showScore(state.scored, [u, v]);
    setStatus(`scored pixel (${u}, ${v}) in ${body.timings_ms.total.toFixed(0)} ms`);
  } catch (err) {
    setStatus(err.message, true);
  }
}

// ------------------------------------------------------------------ drawing

function fmt(x, digits = 3) {
  if (x === null || x === undefined) return "–";
  if (typeof x === "boolean") return x ? "yes" : "no";
  if (Array.isArray(x)) return "[" + x.map((v) => Number(v).toFixed(digits)).join(", ") + "]";
  return typeof x === "number" ? x.toFixed(digits) : String(x);
}

function showScore(s, pixel) {
  const fields = { pixel: fmt(pixel, 0), valid: fmt(s.valid), score: fmt(s.score),
                   seal: fmt(s.seal), wrench: fmt(s.wrench), quality: fmt(s.quality),
                   collision: fmt(s.collision), instance: fmt(s.instance, 0),
                   position: fmt(s.position), reason: s.reason || "–" };
  for (const [key, text] of Object.entries(fields)) {
    document.querySelector(`#score-panel [data-field="${key}"]`).textContent = text;
  }
}

function colormap(t) {  // dark blue → cyan → yellow → red
  t = Math.min(1, Math.max(0, t));
  const r = Math.round(255 * Math.min(1, Math.max(0, 1.8 * t - 0.5)));
  const g = Math.round(255 * Math.min(1, Math.max(0, 1.6 - Math.abs(2.4 * t - 1.2))));
  const b = Math.round(255 * Math.min(1, Math.max(0, 1.2 - 1.8 * t)));
  return [r, g, b];
}

function instanceColour(id) {
  const hue = (id * 137.508) % 360;
  return `hsla(${hue}, 85%, 55%, 0.45)`;
}

function drawDepth() {
  const canvas = $("depth-canvas");
  const ctx = canvas.getContext("2d");
  const scene = state.scene;
  if (!scene) return;
  const g = scene.grid;
  const W = g.width * g.stride, H = g.height * g.stride;
  // Drawn at the canvas's displayed resolution, so marks and text keep their size.
  const Z = Math.max(1, (canvas.clientWidth || W) * (window.devicePixelRatio || 1)) / W;
  state.imageSize = [W, H];
  state.zoom = Z;
  canvas.width = Math.round(W * Z); canvas.height = Math.round(H * Z);
  ctx.setTransform(Z, 0, 0, Z, 0, 0);
  // Depth, colourised between its 2nd and 98th percentile.
  const valid = g.depth_m.filter((d) => d > 0).sort((a, b) => a - b);
  const lo = valid[Math.floor(valid.length * 0.02)] || 0;
  const hi = valid[Math.floor(valid.length * 0.98)] || 1;
  const img = new ImageData(g.width, g.height);
  for (let i = 0; i < g.depth_m.length; i++) {
    const d = g.depth_m[i];
    const c = d > 0 ? colormap(1 - (d - lo) / Math.max(1e-6, hi - lo)).map((x) => x * 0.55 + 40)
      : [0, 0, 0];
    img.data.set([c[0], c[1], c[2], 255], 4 * i);
  }
  const off = document.createElement("canvas");
  off.width = g.width; off.height = g.height;
  off.getContext("2d").putImageData(img, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, 0, 0, W, H);
  if ($("show-scene").checked) {
    for (let i = 0; i < g.labels.length; i++) {
      const lab = g.labels[i];
      if (lab === -1) continue;
      ctx.fillStyle = lab === -2 ? "rgba(120, 140, 170, 0.35)" : instanceColour(lab);
      ctx.fillRect((i % g.width) * g.stride, Math.floor(i / g.width) * g.stride, g.stride,
                   g.stride);
    }
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.font = "bold 12px system-ui";
    for (const inst of scene.instances) {
      ctx.fillStyle = "#fff";
      ctx.fillText(`#${inst.id}${inst.cut_by_border ? " (cut)" : ""}`, inst.pixel[0] * Z + 4,
                   inst.pixel[1] * Z - 4);
    }
    ctx.setTransform(Z, 0, 0, Z, 0, 0);
  }
  if ($("show-heat").checked && state.heat.length) {
    const radius = Math.max(1.5, 0.35 * Math.sqrt(state.heatStep || 8) * g.stride / 2);
    for (const p of state.heat) {
      const [r, gg, b] = colormap(p.value);
      ctx.fillStyle = `rgba(${r}, ${gg}, ${b}, 0.9)`;
      ctx.beginPath(); ctx.arc(p.u, p.v, radius, 0, 2 * Math.PI); ctx.fill();
    }
  }
  // Marks and text in canvas pixels.
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  if (state.predict) {
    ctx.lineWidth = 2;
    ctx.font = "bold 12px system-ui";
    for (const grasp of state.predict.grasps) {
      const [u, v] = [grasp.pixel[0] * Z, grasp.pixel[1] * Z];
      ctx.strokeStyle = "#fff";
      ctx.fillStyle = grasp.rank === 0 ? "#ff3b30" : "#ffcc00";
      ctx.beginPath(); ctx.arc(u, v, 6, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      const label = `${grasp.rank}: ${grasp.score.toFixed(2)}`;
      ctx.fillStyle = "rgba(0,0,0,0.7)";
      ctx.fillRect(u + 8, v - 14, ctx.measureText(label).width + 6, 16);
      ctx.fillStyle = "#fff";
      ctx.fillText(label, u + 11, v - 2);
    }
  }
  if (state.cursor) {
    const [u, v] = [state.cursor[0] * Z, state.cursor[1] * Z];
    ctx.strokeStyle = "#00e5ff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(u - 10, v); ctx.lineTo(u + 10, v);
    ctx.moveTo(u, v - 10); ctx.lineTo(u, v + 10); ctx.stroke();
  }
}

function drawCloud() {
  const canvas = $("cloud-canvas");
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, W, H);
  const scene = state.scene;
  if (!scene || !scene.points.length) return;
  const P = scene.points, n = P.length / 3;
  let cx = 0, cy = 0, cz = 0;
  for (let i = 0; i < n; i++) { cx += P[3 * i]; cy += P[3 * i + 1]; cz += P[3 * i + 2]; }
  cx /= n; cy /= n; cz /= n;
  let radius = 1e-6;
  for (let i = 0; i < n; i++) {
    radius = Math.max(radius, Math.hypot(P[3 * i] - cx, P[3 * i + 1] - cy, P[3 * i + 2] - cz));
  }
  // Orbit about the answer frame's up (+z in the base frame; the scene's up otherwise).
  const up = scene.up;
  const { yaw, pitch, zoom } = state.view;
  const scale = zoom * 0.45 * Math.min(W, H) / radius;
  // A basis with e3 = up: rotate yaw about up, then tilt by pitch.
  const a = Math.abs(up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const dot = a[0] * up[0] + a[1] * up[1] + a[2] * up[2];
  let e1 = [a[0] - dot * up[0], a[1] - dot * up[1], a[2] - dot * up[2]];
  const l1 = Math.hypot(...e1); e1 = e1.map((x) => x / l1);
  const e2 = [up[1] * e1[2] - up[2] * e1[1], up[2] * e1[0] - up[0] * e1[2],
              up[0] * e1[1] - up[1] * e1[0]];
  function project(x, y, z) {
    const d = [x - cx, y - cy, z - cz];
    const p1 = d[0] * e1[0] + d[1] * e1[1] + d[2] * e1[2];
    const p2 = d[0] * e2[0] + d[1] * e2[1] + d[2] * e2[2];
    const p3 = d[0] * up[0] + d[1] * up[1] + d[2] * up[2];
    const rx = Math.cos(yaw) * p1 - Math.sin(yaw) * p2;
    const ry = Math.sin(yaw) * p1 + Math.cos(yaw) * p2;
    const sy = Math.cos(pitch) * ry - Math.sin(pitch) * p3;  // screen down
    const depth = Math.sin(pitch) * ry + Math.cos(pitch) * p3;
    return [W / 2 + scale * rx, H / 2 + scale * sy, depth];
  }
  const order = [];
  for (let i = 0; i < n; i++) order.push(project(P[3 * i], P[3 * i + 1], P[3 * i + 2]));
  for (let i = 0; i < n; i++) {
    const [sx, sy] = order[i];
    const lab = scene.point_labels[i];
    ctx.fillStyle = lab >= 0 ? instanceColour(lab).replace("0.45", "0.95")
      : lab === -2 ? "rgba(120,140,170,0.8)" : "rgba(200,200,200,0.5)";
    ctx.fillRect(sx, sy, 2, 2);
  }
  if (state.predict) {
    ctx.lineWidth = 2;
    for (const grasp of state.predict.grasps) {
      const p = grasp.position, a2 = grasp.approach, len = 0.08;
      const [x0, y0] = project(p[0] - len * a2[0], p[1] - len * a2[1], p[2] - len * a2[2]);
      const [x1, y1] = project(p[0], p[1], p[2]);
      ctx.strokeStyle = grasp.rank === 0 ? "#ff3b30" : "#ffcc00";
      ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke();
      const ang = Math.atan2(y1 - y0, x1 - x0);
      ctx.beginPath(); ctx.moveTo(x1, y1);
      ctx.lineTo(x1 - 8 * Math.cos(ang - 0.4), y1 - 8 * Math.sin(ang - 0.4));
      ctx.lineTo(x1 - 8 * Math.cos(ang + 0.4), y1 - 8 * Math.sin(ang + 0.4));
      ctx.closePath(); ctx.fillStyle = ctx.strokeStyle; ctx.fill();
      ctx.fillStyle = "#fff"; ctx.font = "11px system-ui";
      ctx.fillText(String(grasp.rank), x0 + 3, y0 - 3);
    }
  }
}

function renderList() {
  const list = $("grasp-list");
  list.replaceChildren();
  for (const grasp of (state.predict ? state.predict.grasps : [])) {
    const li = document.createElement("li");
    li.className = "grasp";
    li.dataset.rank = grasp.rank;
    li.tabIndex = 0;
    li.textContent = `score ${grasp.score.toFixed(3)} at (${grasp.pixel.map((x) =>
      x.toFixed(0)).join(", ")})` + (grasp.instance !== null && grasp.instance !== undefined
      ? `, instance ${grasp.instance}` : "");
    const pick = () => scorePixel(Math.round(grasp.pixel[0]), Math.round(grasp.pixel[1]));
    li.addEventListener("click", pick);
    li.addEventListener("keydown", (e) => { if (e.key === "Enter") pick(); });
    list.appendChild(li);
  }
  const body = $("timings").querySelector("tbody");
  body.replaceChildren();
  for (const [stage, ms] of Object.entries(state.predict ? state.predict.timings_ms : {})) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td></td><td></td>`;
    tr.children[0].textContent = stage;
    tr.children[1].textContent = ms.toFixed(1);
    body.appendChild(tr);
  }
  $("warnings").textContent = state.predict ? state.predict.warnings.join(" · ") : "";
  const s = state.scene;
  $("scene-info").textContent = s ? `${s.instances.length} instances; support ` +
    `${s.support ? "found" : "not found"}; up from ${s.up_source}` : "–";
}

function renderAll() {
  drawDepth();
  drawCloud();
  renderList();
}

// ------------------------------------------------------------------ events

function canvasPixel(canvas, event) {
  // Image pixel (u, v) under the pointer.
  const rect = canvas.getBoundingClientRect();
  const [W, H] = state.imageSize || [canvas.width, canvas.height];
  return [Math.min(W - 1, Math.max(0, Math.floor((event.clientX - rect.left) * W / rect.width))),
          Math.min(H - 1, Math.max(0, Math.floor((event.clientY - rect.top) * H / rect.height)))];
}

function init() {
  $("controls").addEventListener("submit", (e) => { e.preventDefault(); run(); });
  $("load-example").addEventListener("click", () => useExample().catch((err) =>
    setStatus(err.message, true)));
  $("depth-file").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    if (file) { state.meta = state.meta || {}; await useDepth(file, file.name);
                setStatus(`depth ${file.name} loaded`); }
  });
  $("intrinsics-file").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    if (!file) return;
    try { fillIntrinsics(parseIntrinsicsText(await file.text())); setStatus("intrinsics read"); }
    catch (err) { setStatus(err.message, true); }
  });
  $("extrinsics-file").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    if (!file) return;
    try {
      state.meta = { ...(state.meta || {}), camera_to_base: parseExtrinsicsText(await file.text()) };
      setStatus("extrinsics read");
    } catch (err) { setStatus(err.message, true); }
  });
  for (const id of ["show-scene", "show-heat"]) $(id).addEventListener("change", drawDepth);
  window.addEventListener("resize", () => { drawDepth(); });
  const depthCanvas = $("depth-canvas");
  depthCanvas.addEventListener("click", (e) => {
    if (state.scene) scorePixel(...canvasPixel(depthCanvas, e));
  });
  depthCanvas.addEventListener("keydown", (e) => {
    if (!state.scene) return;
    const g = state.scene.grid;
    const step = e.shiftKey ? 16 : 4;
    const c = state.cursor || [Math.floor(g.width * g.stride / 2), Math.floor(g.height * g.stride / 2)];
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step],
                    ArrowDown: [0, step] };
    if (moves[e.key]) {
      e.preventDefault();
      state.cursor = [Math.max(0, c[0] + moves[e.key][0]), Math.max(0, c[1] + moves[e.key][1])];
      drawDepth();
    } else if (e.key === "Enter" || e.key === " ") {
      e.preventDefault();
      scorePixel(c[0], c[1]);
    }
  });
  const cloud = $("cloud-canvas");
  let drag = null;
  cloud.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY];
                                                 cloud.setPointerCapture(e.pointerId); });
  cloud.addEventListener("pointerup", () => { drag = null; });
  cloud.addEventListener("pointermove", (e) => {
    if (!drag) return;
    state.view.yaw += (e.clientX - drag[0]) * 0.01;
    state.view.pitch = Math.max(0, Math.min(Math.PI, state.view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    drawCloud();
  });
  cloud.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.view.zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1;
    drawCloud();
  }, { passive: false });
  cloud.addEventListener("keydown", (e) => {
    const v = state.view;
    const keys = { ArrowLeft: () => { v.yaw -= 0.1; }, ArrowRight: () => { v.yaw += 0.1; },
                   ArrowUp: () => { v.pitch = Math.max(0, v.pitch - 0.1); },
                   ArrowDown: () => { v.pitch = Math.min(Math.PI, v.pitch + 0.1); },
                   "+": () => { v.zoom *= 1.1; }, "=": () => { v.zoom *= 1.1; },
                   "-": () => { v.zoom /= 1.1; } };
    if (keys[e.key]) { e.preventDefault(); keys[e.key](); drawCloud(); }
  });
  loadExamples();
}

window.viewerState = state;  // read by the browser test
init();
