"""The labeller's page (``/`` of :mod:`tools.labels.label_server`): one HTML document with its style and script,
nothing fetched but the API and the ROI images. The ROI is an SVG whose user units are ROI pixels, so a box's
numbers on the page are the ones saved."""

from daemon.status_page import HOUSE_CSS

PAGE = ("""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>binpick label</title>
<style>
""" + HOUSE_CSS + """header { background: var(--head); color: #e6edf3; display: flex; align-items: center; gap: 14px;
  flex-wrap: wrap; padding: 10px 20px; }
#frame-label { font-size: 18px; font-weight: 600; font-variant-numeric: tabular-nums; }
#dirty { color: #f0b72f; font-weight: 600; }
button { font: inherit; padding: 4px 12px; border-radius: 5px; border: 1px solid #8b98a5; background: #f6f8fa;
  cursor: pointer; }
#save { background: var(--ok); color: #fff; border-color: var(--ok); font-weight: 600; }
#message { flex: 1; min-width: 220px; }
#message.error { color: #ff7b72; font-weight: 600; }
main { display: grid; grid-template-columns: auto minmax(300px, 1fr); gap: 16px; padding: 16px 20px;
  align-items: start; }
#roi { display: block; background: #0d1117; user-select: none; touch-action: none; }
.box { fill: rgba(255, 255, 255, .06); stroke-width: 1.2; cursor: move; }
.box.difficult { stroke-dasharray: 4 2; }
.box.selected { stroke-width: 2; fill: rgba(255, 255, 255, .16); }
.box.outside { stroke: #ff3b30 !important; }
.axis { stroke-width: .8; pointer-events: none; }
.handle { fill: #fff; stroke: #161b22; stroke-width: .8; }
.handle.rot { cursor: grab; } .handle.len, .handle.wid { cursor: crosshair; }
th, td { padding: 2px 6px; border-bottom: 1px solid var(--line); text-align: left; white-space: nowrap; }
td.num, th.num { text-align: right; }
tr.selected td { background: #ddf4ff; }
tr.outside td { color: var(--fault); }
#boxes tr { cursor: pointer; }
kbd { border: 1px solid var(--line); border-bottom-width: 2px; border-radius: 3px; padding: 0 4px;
  font: 12px ui-monospace, monospace; background: #f6f8fa; }
.side { display: flex; flex-direction: column; gap: 16px; min-width: 0; }
.row { display: flex; gap: 10px; align-items: center; flex-wrap: wrap; }
</style>
</head>
<body>
<header>
  <span class="brand">BINPICK LABEL</span>
  <button id="prev" title="previous frame (PageUp or ,)">&larr;</button>
  <span id="frame-label">loading</span>
  <button id="next" title="next frame (PageDown or .)">&rarr;</button>
  <button id="save" title="save this frame (Enter or Ctrl+S)">Save</button>
  <span id="dirty"></span>
  <span id="message"></span>
</header>
<noscript><p>&nbsp;This page needs JavaScript; the API is at /api/frames.</p></noscript>
<main>
  <section class="panel">
    <svg id="roi" xmlns="http://www.w3.org/2000/svg"></svg>
  </section>
  <div class="side">
    <section class="panel"><h2>Selected box</h2>
      <div class="row">
        <label>class <select id="class"></select></label>
        <label><input type="checkbox" id="difficult"> difficult</label>
        <button id="delete">Delete</button> <button id="add">Add box</button>
      </div>
    </section>
    <section class="panel"><h2>Boxes (ROI px)</h2><table id="boxes"></table></section>
    <section class="panel"><h2>Keyboard</h2>
      <table id="shortcuts">
        <tr><td><kbd>drag</kbd> a box</td><td>move it</td></tr>
        <tr><td><kbd>drag</kbd> the round handle</td><td>rotate it</td></tr>
        <tr><td><kbd>drag</kbd> a square handle</td><td>its length or width (about its centre)</td></tr>
        <tr><td><kbd>double-click</kbd> the image</td><td>add a box there</td></tr>
        <tr><td><kbd>&larr;</kbd> <kbd>&rarr;</kbd> <kbd>&uarr;</kbd> <kbd>&darr;</kbd></td>
          <td>move 1 px (<kbd>Shift</kbd>: 10 px)</td></tr>
        <tr><td><kbd>q</kbd> / <kbd>e</kbd></td>
          <td>rotate 1&deg; counter-clockwise / clockwise (<kbd>Shift</kbd>: 10&deg;)</td></tr>
        <tr><td><kbd>w</kbd> / <kbd>s</kbd></td><td>length +1 / &minus;1 px (<kbd>Shift</kbd>: 10 px)</td></tr>
        <tr><td><kbd>d</kbd> / <kbd>a</kbd></td><td>width +1 / &minus;1 px (<kbd>Shift</kbd>: 10 px)</td></tr>
        <tr><td><kbd>1</kbd> &hellip; <kbd>9</kbd></td><td>class 1 &hellip; 9</td></tr>
        <tr><td><kbd>x</kbd></td><td>mark / unmark difficult</td></tr>
        <tr><td><kbd>n</kbd></td><td>new box in the middle</td></tr>
        <tr><td><kbd>Delete</kbd> <kbd>Backspace</kbd></td><td>delete the box</td></tr>
        <tr><td><kbd>Tab</kbd> / <kbd>Shift</kbd>+<kbd>Tab</kbd></td><td>select the next / previous box</td></tr>
        <tr><td><kbd>Esc</kbd></td><td>select none</td></tr>
        <tr><td><kbd>Enter</kbd> <kbd>Ctrl</kbd>+<kbd>S</kbd></td><td>save the frame</td></tr>
        <tr><td><kbd>PageDown</kbd> <kbd>.</kbd> / <kbd>PageUp</kbd> <kbd>,</kbd></td>
          <td>next / previous frame</td></tr>
      </table>
    </section>
  </div>
</main>
<script>
"use strict";
const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const ZOOM = 2;  // screen px per ROI px
const COLORS = ["#2fbf71", "#54aeff", "#f0b72f", "#e85aad", "#a371f7", "#ff8c42", "#3dd6d0", "#d4e157", "#ff6b6b"];
let meta = null, pos = 0, boxes = [], sel = -1, dirty = false, drag = null;

function norm(b) {
  let [cx, cy, l, w, a] = b.rbox;
  l = Math.max(l, 1); w = Math.max(w, 1);
  if (w > l) { [l, w] = [w, l]; a += 90; }
  a = ((a % 180) + 180) % 180;
  b.rbox = [cx, cy, l, w, a];
}
function axes(b) {
  const r = b.rbox[4] * Math.PI / 180;
  return [[Math.cos(r), -Math.sin(r)], [Math.sin(r), Math.cos(r)]];  // long axis u, short axis v (FORMATS.md §1)
}
function at(b, su, sv) {
  const [u, v] = axes(b), [cx, cy, l, w] = b.rbox;
  return [cx + su * l / 2 * u[0] + sv * w / 2 * v[0], cy + su * l / 2 * u[1] + sv * w / 2 * v[1]];
}
function corners(b) { return [[-1, -1], [1, -1], [1, 1], [-1, 1]].map(([su, sv]) => at(b, su, sv)); }
function outside(b) {
  const s = meta.roi_size_px;
  return corners(b).some(([x, y]) => x < -0.5 || y < -0.5 || x > s - 0.5 || y > s - 0.5);
}
function color(b) { const k = meta.classes.indexOf(b.cls); return k < 0 ? "#ff3b30" : COLORS[k % COLORS.length]; }
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function fmt(v) { return v.toFixed(1); }

function setMessage(text, error) { $("message").textContent = text; $("message").className = error ? "error" : ""; }
function setDirty(d) { dirty = d; $("dirty").textContent = d ? "unsaved changes" : ""; }
function changed() { boxes.forEach(norm); setDirty(true); render(); }

function render() {
  const svg = $("roi"), s = meta.roi_size_px;
  svg.querySelectorAll(".layer").forEach((n) => n.remove());
  const layer = el("g", { class: "layer" }, svg);
  boxes.forEach((b, i) => {
    const c = color(b);
    const cls = "box" + (i === sel ? " selected" : "") + (b.difficult ? " difficult" : "") +
      (outside(b) ? " outside" : "");
    el("polygon", { class: cls, "data-index": i, stroke: c, points: corners(b).map((p) => p.join(",")).join(" ") },
      layer);
    const [p, q] = [at(b, -1, 0), at(b, 1, 0)];
    el("line", { class: "axis", stroke: c, x1: p[0], y1: p[1], x2: q[0], y2: q[1] }, layer);
  });
  if (sel >= 0) {
    const b = boxes[sel], [u] = axes(b), [cx, cy, l] = b.rbox;
    const r = [cx + (l / 2 + 8) * u[0], cy + (l / 2 + 8) * u[1]];
    el("circle", { class: "handle rot", cx: r[0], cy: r[1], r: 3.5 }, layer);
    const [lp, wp] = [at(b, 1, 0), at(b, 0, 1)];
    el("rect", { class: "handle len", x: lp[0] - 2.5, y: lp[1] - 2.5, width: 5, height: 5 }, layer);
    el("rect", { class: "handle wid", x: wp[0] - 2.5, y: wp[1] - 2.5, width: 5, height: 5 }, layer);
  }
  const table = $("boxes");
  table.replaceChildren();
  const head = table.insertRow();
  ["#", "class", "cx", "cy", "length", "width", "angle°", "difficult"].forEach((h, j) => {
    const th = document.createElement("th"); th.textContent = h; th.className = j >= 2 && j < 7 ? "num" : "";
    head.appendChild(th);
  });
  boxes.forEach((b, i) => {
    const r = table.insertRow();
    r.className = (i === sel ? "selected " : "") + (outside(b) ? "outside" : "");
    r.dataset.index = i;
    [String(i + 1), b.cls, ...b.rbox.map(fmt), b.difficult ? "yes" : ""].forEach((t, j) => {
      const td = r.insertCell(); td.textContent = t; td.className = j >= 2 && j < 7 ? "num" : "";
    });
    r.onclick = () => { sel = i; render(); };
  });
  $("class").disabled = $("difficult").disabled = $("delete").disabled = sel < 0;
  if (sel >= 0) { $("class").value = boxes[sel].cls; $("difficult").checked = boxes[sel].difficult; }
  const out = boxes.filter(outside).length;
  if (out) setMessage(out + " box(es) reach outside the ROI (red): move them in before saving", true);
  $("roi").dataset.boxes = boxes.length;
}

async function api(path, options) {
  const r = await fetch(path, { cache: "no-store", ...options });
  const body = await r.json().catch(() => ({ error: r.status + " " + r.statusText }));
  if (!r.ok) throw new Error(body.error || r.status);
  return body;
}
async function load(k) {
  pos = Math.max(0, Math.min(meta.frames.length - 1, k));
  const index = meta.frames[pos].index;
  document.body.dataset.loaded = "";
  const f = await api("/api/frames/" + index);
  boxes = f.objects.map((o) => ({ rbox: o.rbox.slice(), cls: o.class, difficult: !!o.difficult,
    vf: o.visible_fraction ?? 1.0 }));
  sel = -1; setDirty(false);
  const svg = $("roi"), s = meta.roi_size_px;
  svg.replaceChildren();
  svg.setAttribute("viewBox", [-0.5, -0.5, s, s].join(" "));
  svg.setAttribute("width", s * ZOOM); svg.setAttribute("height", s * ZOOM);
  if (f.roi) {
    el("image", { href: "/api/frames/" + index + "/roi.png", x: -0.5, y: -0.5, width: s, height: s,
      preserveAspectRatio: "none", style: "image-rendering: pixelated" }, svg);
  }
  $("frame-label").textContent = "frame " + String(index).padStart(6, "0") + " (" + (pos + 1) + " of " +
    meta.frames.length + ") · " + (f.source === "labels" ? "its labels" : "the model's boxes");
  setMessage(f.roi ? boxes.length + " boxes from " + (f.source === "labels" ? "its labels" : "the model") : f.message,
    !f.roi);
  render();
  document.body.dataset.loaded = String(index);
}
function go(step) {
  if (dirty && !confirm("This frame has unsaved changes. Leave it?")) return;
  load(pos + step).catch((e) => setMessage(e.message, true));
}
async function save() {
  const index = meta.frames[pos].index;
  try {
    const body = JSON.stringify({ objects: boxes.map((b) => ({ rbox: b.rbox, class: b.cls, difficult: b.difficult,
      visible_fraction: b.vf })) });
    const r = await api("/api/frames/" + index, { method: "POST", headers: { "Content-Type": "application/json" },
      body });
    boxes = r.objects.map((o) => ({ rbox: o.rbox.slice(), cls: o.class, difficult: !!o.difficult,
      vf: o.visible_fraction }));
    meta.frames[pos].labelled = true;
    setDirty(false); render();
    setMessage("saved " + r.saved + " boxes to frame " + index);
  } catch (e) {
    setMessage("not saved: " + e.message, true);
  }
}
function add(x, y) {
  const s = meta.roi_size_px;
  boxes.push({ rbox: [x ?? (s - 1) / 2, y ?? (s - 1) / 2, 60, 16, 0],
    cls: sel >= 0 ? boxes[sel].cls : meta.classes[0], difficult: false, vf: 1.0 });
  sel = boxes.length - 1; changed();
}
function remove() { if (sel < 0) return; boxes.splice(sel, 1); sel = Math.min(sel, boxes.length - 1); changed(); }

function svgPoint(e) {
  const svg = $("roi"), p = svg.createSVGPoint();
  p.x = e.clientX; p.y = e.clientY;
  const q = p.matrixTransform(svg.getScreenCTM().inverse());
  return [q.x, q.y];
}
$("roi").addEventListener("pointerdown", (e) => {
  const t = e.target, p = svgPoint(e);
  if (t.classList.contains("handle")) {
    drag = { mode: t.classList.contains("rot") ? "rot" : t.classList.contains("len") ? "len" : "wid" };
  } else if (t.classList.contains("box")) {
    sel = Number(t.dataset.index);
    drag = { mode: "move", p0: p, c0: boxes[sel].rbox.slice(0, 2) };
  } else { sel = -1; drag = null; render(); return; }
  $("roi").setPointerCapture(e.pointerId);
  e.preventDefault();
  render();
});
$("roi").addEventListener("pointermove", (e) => {
  if (!drag || sel < 0) return;
  const b = boxes[sel], p = svgPoint(e), [u, v] = axes(b), d = [p[0] - b.rbox[0], p[1] - b.rbox[1]];
  if (drag.mode === "move") {
    b.rbox[0] = drag.c0[0] + p[0] - drag.p0[0]; b.rbox[1] = drag.c0[1] + p[1] - drag.p0[1];
  } else if (drag.mode === "rot") {
    b.rbox[4] = Math.atan2(-d[1], d[0]) * 180 / Math.PI;
  } else if (drag.mode === "len") {
    b.rbox[2] = 2 * Math.abs(d[0] * u[0] + d[1] * u[1]);
  } else {
    b.rbox[3] = 2 * Math.abs(d[0] * v[0] + d[1] * v[1]);
  }
  changed();
});
for (const name of ["pointerup", "pointercancel"]) $("roi").addEventListener(name, () => { drag = null; });
$("roi").addEventListener("dblclick", (e) => {
  if (e.target.classList.contains("box") || e.target.classList.contains("handle")) return;
  const [x, y] = svgPoint(e);
  add(x, y);
});

document.addEventListener("keydown", (e) => {
  if (!meta) return;
  const tag = e.target.tagName;
  if ((tag === "SELECT" || tag === "INPUT") && e.key !== "Escape") return;
  const key = e.key.length === 1 ? e.key.toLowerCase() : e.key, big = e.shiftKey;
  if ((e.ctrlKey || e.metaKey) && key === "s") { e.preventDefault(); save(); return; }
  if (e.ctrlKey || e.metaKey || e.altKey) return;
  const step = big ? 10 : 1, b = sel >= 0 ? boxes[sel] : null;
  const edits = {
    ArrowLeft: () => { b.rbox[0] -= step; }, ArrowRight: () => { b.rbox[0] += step; },
    ArrowUp: () => { b.rbox[1] -= step; }, ArrowDown: () => { b.rbox[1] += step; },
    q: () => { b.rbox[4] += step; }, e: () => { b.rbox[4] -= step; },
    w: () => { b.rbox[2] += step; }, s: () => { b.rbox[2] -= step; },
    d: () => { b.rbox[3] += step; }, a: () => { b.rbox[3] -= step; },
    x: () => { b.difficult = !b.difficult; },
  };
  if (edits[key] && b) { edits[key](); changed(); }
  else if (/^[1-9]$/.test(key) && b && Number(key) <= meta.classes.length) {
    b.cls = meta.classes[Number(key) - 1]; changed();
  } else if (key === "n") add();
  else if ((key === "Delete" || key === "Backspace") && b) remove();
  else if (key === "Tab" && boxes.length) {
    const n = boxes.length;
    sel = sel < 0 ? (big ? n - 1 : 0) : (sel + (big ? n - 1 : 1)) % n; render();
  } else if (key === "Escape") { sel = -1; render(); }
  else if (key === "Enter") save();
  else if (key === "PageDown" || key === ".") go(1);
  else if (key === "PageUp" || key === ",") go(-1);
  else return;
  e.preventDefault();
});
$("class").addEventListener("change", () => { if (sel >= 0) { boxes[sel].cls = $("class").value; changed(); } });
$("difficult").addEventListener("change", () => {
  if (sel >= 0) { boxes[sel].difficult = $("difficult").checked; changed(); }
});
$("delete").onclick = remove;
$("add").onclick = () => add();
$("save").onclick = save;
$("prev").onclick = () => go(-1);
$("next").onclick = () => go(1);
window.addEventListener("beforeunload", (e) => { if (dirty) e.preventDefault(); });

(async () => {
  try {
    meta = await api("/api/frames");
    $("class").replaceChildren(...meta.classes.map((c, k) => {
      const o = document.createElement("option"); o.value = c; o.textContent = (k + 1) + " " + c; return o;
    }));
    if (!meta.frames.length) { $("frame-label").textContent = "no frames"; return; }
    const first = meta.frames.findIndex((f) => !f.labelled);
    await load(first < 0 ? 0 : first);
  } catch (e) {
    setMessage(e.message, true);
  }
})();
</script>
</body>
</html>
""").encode()
