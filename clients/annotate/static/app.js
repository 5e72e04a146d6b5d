// keyloc annotate: the page. All state lives on the server; every action posts JSON and redraws from the reply.
//
// Pixel convention (OpenCV): (u, v) = (column, row) of the IMAGE, integer coordinates are pixel centres, (0, 0) is
// the centre of the top-left pixel. The <img> may be displayed at another CSS size, so a click at CSS offset
// (x, y) inside the image's rect maps to u = x * W / rect.width - 0.5, v = y * H / rect.height - 0.5.
// The SVG overlay uses viewBox "-0.5 -0.5 W H", so its user coordinates are exactly (u, v).
"use strict";

const $ = (id) => document.getElementById(id);
const img = $("view");
const svg = $("overlay");
const stage = $("stage");
const SVGNS = "http://www.w3.org/2000/svg";
const DRAG_PX = 4; // CSS pixels of movement that turn a press into a drag
let state = null;
let selected = null;
let queue = Promise.resolve(); // requests run one at a time, in order

function api(path, body) {
  const run = async () => {
    stage.classList.add("busy");
    try {
      const opts = body === undefined ? {} : {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
      };
      const r = await fetch(path, opts);
      let data;
      try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}: the server's answer is not JSON` }; }
      if (!r.ok || data.error) { showError(data.error || `HTTP ${r.status}`); return null; }
      hideError();
      draw(data);
      return data;
    } catch (e) {
      showError(`The annotation server does not answer (${e.message}). Is keyloc annotate still running?`);
      return null;
    } finally {
      stage.classList.remove("busy");
    }
  };
  queue = queue.then(run, run);
  return queue;
}

function showError(msg) { $("error-text").textContent = msg; $("error").hidden = false; }
function hideError() { $("error").hidden = true; }

function setMessage(msg, miss) {
  const m = $("message");
  m.textContent = msg || "";
  m.classList.toggle("miss", !!miss);
}

// ------------------------------------------------------------------------------------------------ drawing

function draw(s) {
  state = s;
  if (s.mesh_error) showError(s.mesh_error);
  if (s.mesh) {
    const m = s.mesh;
    $("mesh-info").textContent = `${m.path} · ${m.n_vertices} vertices, ${m.n_faces} faces · units ${m.units} · ` +
      `diameter ${(m.diameter * 1000).toFixed(1)} mm · scene ${s.scene}`;
  } else {
    $("mesh-info").textContent = "no mesh loaded";
  }
  if (s.image) {
    img.src = s.image.src;
    img.dataset.rev = s.image.rev;
  }
  stage.classList.toggle("empty", !img.getAttribute("src"));
  if (s.view) {
    img.width = s.view.width;
    img.height = s.view.height;
    svg.setAttribute("viewBox", `-0.5 -0.5 ${s.view.width} ${s.view.height}`);
  }
  if (!$("file-path").value) $("file-path").value = s.out;
  $("root-hint").textContent = `Paths are relative to ${s.root} (or the --out file ${s.out}).`;
  if (s.message !== undefined && s.message !== null) setMessage(s.message, s.miss === true);
  $("undo").disabled = !s.can_undo;
  const sel = $("seed-method");
  if (!sel.options.length) for (const name of s.seeders) sel.add(new Option(name, name, name === "fps", name === "fps"));
  drawList(s.keypoints || []);
  drawMarkers(s.keypoints || []);
}

function setData(el, k) {
  el.dataset.id = k.id;
  el.dataset.name = k.name;
  el.dataset.source = k.source;
  // (u, v) sent for the click that made this point (empty for seeded/loaded points), and the exact xyz returned
  el.dataset.u = k.uv_sent ? k.uv_sent[0] : "";
  el.dataset.v = k.uv_sent ? k.uv_sent[1] : "";
  [el.dataset.x, el.dataset.y, el.dataset.z] = k.xyz;
  if (k.uv) {
    el.dataset.pu = k.uv[0] === null ? "" : k.uv[0];
    el.dataset.pv = k.uv[1] === null ? "" : k.uv[1];
    el.dataset.vis = k.vis;
  }
}

function isHidden(k) { return k.vis === 1 || k.vis === 2; }

function drawMarkers(kps) {
  // labels go in a layer under every marker, so that no label ever covers another point
  const labels = document.createElementNS(SVGNS, "g");
  labels.classList.add("labels");
  const dots = document.createElementNS(SVGNS, "g");
  dots.classList.add("dots");
  for (const k of kps) {
    if (!k.uv || k.uv[0] === null || k.vis === 0) continue; // outside this view
    const g = document.createElementNS(SVGNS, "g");
    g.classList.add("marker");
    if (isHidden(k)) g.classList.add("hidden");
    if (k.id === selected) g.classList.add("selected");
    setData(g, k);
    const c = document.createElementNS(SVGNS, "circle");
    c.setAttribute("cx", k.uv[0]);
    c.setAttribute("cy", k.uv[1]);
    c.setAttribute("r", 5);
    const title = document.createElementNS(SVGNS, "title");
    title.textContent = `${k.name}: ${k.xyz.join(", ")} m (${k.vis_name})`;
    g.append(c, title);
    dots.append(g);
    const t = document.createElementNS(SVGNS, "text");
    t.classList.add("label");
    if (isHidden(k)) t.classList.add("hidden");
    t.setAttribute("x", k.uv[0] + 7);
    t.setAttribute("y", k.uv[1] - 6);
    t.textContent = k.name;
    labels.append(t);
  }
  svg.replaceChildren(labels, dots);
}

function fmt(x) { return Number(x).toFixed(6); }

function drawList(kps) {
  const ol = $("kp-list");
  ol.replaceChildren();
  $("kp-count").textContent = kps.length;
  for (const k of kps) {
    const li = document.createElement("li");
    li.classList.add("kp");
    if (isHidden(k)) li.classList.add("hidden");
    if (k.id === selected) li.classList.add("selected");
    setData(li, k);
    const name = document.createElement("input");
    name.className = "name";
    name.value = k.name;
    name.title = "rename (Enter)";
    name.addEventListener("change", () => api("/api/rename", { id: k.id, name: name.value }));
    const xyz = document.createElement("span");
    xyz.className = "xyz";
    xyz.textContent = ` (${fmt(k.xyz[0])}, ${fmt(k.xyz[1])}, ${fmt(k.xyz[2])}) m`;
    xyz.title = `exact: ${k.xyz.join(", ")}` + (k.uv_sent ? `\nclicked at (u, v) = (${k.uv_sent.join(", ")})` : "");
    const src = document.createElement("span");
    src.className = "src";
    src.textContent = k.source;
    const vis = document.createElement("span");
    vis.className = "vis";
    vis.textContent = k.vis_name && k.vis !== 3 ? (isHidden(k) ? `hidden (${k.vis_name})` : k.vis_name) : "";
    const del = document.createElement("button");
    del.type = "button";
    del.className = "delete";
    del.textContent = "×";
    del.title = `delete ${k.name}`;
    del.addEventListener("click", () => api("/api/delete", { id: k.id }));
    li.addEventListener("mouseenter", () => highlight(k.id));
    li.append(name, xyz, src, vis, " ", del);
    ol.append(li);
  }
}

function highlight(id) {
  selected = id;
  for (const el of document.querySelectorAll(".marker, .kp")) el.classList.toggle("selected", Number(el.dataset.id) === id);
}

// ------------------------------------------------------------------------------------------------ pointer

function imagePixel(clientX, clientY) {
  const r = img.getBoundingClientRect();
  const W = state.view.width, H = state.view.height;
  return { u: (clientX - r.left) * W / r.width - 0.5, v: (clientY - r.top) * H / r.height - 0.5, sx: W / r.width, sy: H / r.height };
}

let press = null;

svg.addEventListener("contextmenu", (e) => e.preventDefault());
svg.addEventListener("pointerdown", (e) => {
  if (!state || !state.view) return;
  press = { x: e.clientX, y: e.clientY, button: e.button, shift: e.shiftKey, drag: false };
  svg.setPointerCapture(e.pointerId);
});
svg.addEventListener("pointermove", (e) => {
  if (press && Math.hypot(e.clientX - press.x, e.clientY - press.y) > DRAG_PX) press.drag = true;
});
svg.addEventListener("pointerup", (e) => {
  if (!press || !state || !state.view) return;
  const p = press;
  press = null;
  const a = imagePixel(p.x, p.y);
  if (p.drag) {
    const du = (e.clientX - p.x) * a.sx, dv = (e.clientY - p.y) * a.sy;
    if (p.shift || p.button === 2) api("/api/view", { pan: [du, dv] });
    else api("/api/view", { orbit: [du, dv] });
    return;
  }
  if (p.button !== 0) return;
  addPending(a.u, a.v);
  api("/api/click", { u: a.u, v: a.v, rev: Number(img.dataset.rev) });
});

function addPending(u, v) {
  const g = document.createElementNS(SVGNS, "g");
  g.classList.add("marker", "pending");
  g.dataset.u = u;
  g.dataset.v = v;
  const c = document.createElementNS(SVGNS, "circle");
  c.setAttribute("cx", u);
  c.setAttribute("cy", v);
  c.setAttribute("r", 5);
  g.append(c);
  svg.append(g);
}

let wheel = 0, wheelTimer = null;
svg.addEventListener("wheel", (e) => {
  e.preventDefault();
  wheel += e.deltaY;
  clearTimeout(wheelTimer);
  wheelTimer = setTimeout(() => {
    const factor = Math.min(4, Math.max(0.25, Math.exp(wheel * 0.0015)));
    wheel = 0;
    api("/api/view", { zoom: factor });
  }, 120);
}, { passive: false });

// ------------------------------------------------------------------------------------------------ controls

for (const b of document.querySelectorAll("#view-controls button")) {
  b.addEventListener("click", () => {
    const d = b.dataset;
    if (d.yaw) api("/api/view", { yaw: Number(d.yaw) * Math.PI / 180 });
    else if (d.pitch) api("/api/view", { pitch: Number(d.pitch) * Math.PI / 180 });
    else if (d.zoom) api("/api/view", { zoom: Number(d.zoom) });
    else if (d.pan) api("/api/view", { pan: d.pan.split(",").map(Number) });
    else if (b.id === "reset-view") api("/api/view", { reset: true });
  });
}
$("undo").addEventListener("click", () => api("/api/undo", {}));
$("clear").addEventListener("click", () => api("/api/clear", {}));
$("retry").addEventListener("click", () => api("/api/retry", {}));
$("dismiss").addEventListener("click", hideError);
document.addEventListener("keydown", (e) => {
  if ((e.ctrlKey || e.metaKey) && e.key === "z" && e.target.tagName !== "INPUT") { e.preventDefault(); api("/api/undo", {}); }
});

$("seed-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const mm = $("seed-spacing").value;
  setMessage(`running ${$("seed-method").value}…`, false);
  const btn = $("seed-run");
  btn.disabled = true;
  api("/api/seed", {
    method: $("seed-method").value,
    n: Number($("seed-n").value),
    seed: Number($("seed-seed").value),
    views: Number($("seed-views").value),
    min_spacing_m: mm === "" ? null : Number(mm) / 1000,
    mode: $("seed-mode").value,
  }).finally(() => { btn.disabled = false; });
});
$("file-form").addEventListener("submit", (e) => { e.preventDefault(); api("/api/save", { path: $("file-path").value }); });
$("load").addEventListener("click", () => api("/api/load", { path: $("file-path").value }));

api("/api/state");
