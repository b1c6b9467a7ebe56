"""The status page a technician opens (``/`` of :mod:`daemon.status_http`): one HTML document with its style and
script, which polls ``/api/status`` and ``/api/targets`` each second and shows the annotated frame."""

HOUSE_CSS = """:root { --bg: #eceff3; --panel: #fff; --ink: #1d232a; --muted: #5c6773; --line: #dde2e7; --head: #161b22;
  --ok: #1a7f37; --warn: #bf8700; --fault: #cf222e; --unknown: #57606a; }
* { box-sizing: border-box; }
body { margin: 0; background: var(--bg); color: var(--ink);
  font: 14px/1.4 system-ui, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; }
.brand { color: #8b98a5; font-weight: 600; letter-spacing: .05em; }
.panel { background: var(--panel); border: 1px solid var(--line); border-radius: 6px; padding: 10px 14px; }
h2 { margin: 0 0 6px; color: var(--muted); font-size: 12px; letter-spacing: .06em; text-transform: uppercase; }
table { width: 100%; border-collapse: collapse; font-variant-numeric: tabular-nums; }
"""
"""The house style both browser pages share (the status page and `binpick label`'s): palette, type, panels,
tables."""

PAGE = ("""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>binpick status</title>
<style>
""" + HOUSE_CSS + """[hidden] { display: none !important; }
header { background: var(--head); color: #e6edf3; display: flex; align-items: center; gap: 18px;
  flex-wrap: wrap; padding: 12px 20px; }
#state { background: var(--unknown); color: #fff; border-radius: 6px; padding: 4px 16px;
  font-size: 28px; font-weight: 700; letter-spacing: .03em; text-transform: uppercase; }
#state.ok { background: var(--ok); } #state.warn { background: var(--warn); }
#state.fault { background: var(--fault); }
#code { color: #8b98a5; font-size: 13px; }
#message { flex: 1; min-width: 220px; font-size: 18px; }
.facts { display: flex; gap: 18px; color: #8b98a5; font-size: 13px; }
.facts b { color: #e6edf3; font-weight: 600; font-variant-numeric: tabular-nums; }
#conn.down b { color: #ff7b72; }
main { display: grid; grid-template-columns: minmax(0, 3fr) minmax(320px, 2fr); gap: 16px; padding: 16px 20px;
  align-items: start; }
@media (max-width: 900px) { main { grid-template-columns: 1fr; } }
.side { display: flex; flex-direction: column; gap: 16px; min-width: 0; }
#frame-box { background: #0d1117; border-radius: 4px; min-height: 320px; display: flex;
  align-items: center; justify-content: center; }
#frame { display: block; width: 100%; height: auto; max-height: calc(100vh - 150px); object-fit: contain; }
body.stale #frame { opacity: .45; }
#noframe { color: #8b98a5; font-size: 16px; }
.scroll { overflow-x: auto; }
th, td { padding: 3px 8px; border-bottom: 1px solid var(--line); text-align: left; white-space: nowrap; }
tr:last-child td { border-bottom: 0; }
th { color: var(--muted); font-size: 12px; font-weight: 600; }
td.num, th.num { text-align: right; }
tr.next td { background: #dafbe1; font-weight: 600; }
tr.total td { border-top: 2px solid var(--line); font-weight: 600; }
td.bad { color: var(--fault); font-weight: 700; }
.bar { height: 8px; min-width: 1px; background: #54aeff; border-radius: 2px; }
td.barcell { width: 40%; }
.empty { color: var(--muted); font-style: italic; }
</style>
</head>
<body>
<header>
  <span class="brand">BINPICK</span>
  <span id="state">connecting</span><span id="code"></span>
  <span id="message"></span>
  <span class="facts">
    <span>cycle <b id="cycle">–</b></span><span>fps <b id="fps">–</b></span>
    <span>uptime <b id="uptime">–</b></span><span>version <b id="version">–</b></span>
    <span id="conn">updated <b>–</b></span>
  </span>
</header>
<noscript><p>&nbsp;This page needs JavaScript; the raw data is at /api/status and /api/targets.</p></noscript>
<main>
  <section class="panel">
    <h2>Annotated frame</h2>
    <div id="frame-box"><img id="frame" alt="annotated frame" hidden><span id="noframe">no frame yet</span></div>
  </section>
  <div class="side">
    <section class="panel"><h2>Pick targets</h2><div class="scroll"><table id="targets"></table></div></section>
    <section class="panel"><h2>Not pickable <span id="rejected-count"></span></h2>
      <div class="scroll"><table id="rejected"></table></div></section>
    <section class="panel"><h2>Stage timings (ms)</h2><table id="timings"></table></section>
    <section class="panel"><h2>Faults</h2><table id="faults"></table></section>
    <section class="panel"><h2>Camera · markers · model</h2><table id="info"></table></section>
  </div>
</main>
<script>
"use strict";
const $ = (id) => document.getElementById(id);
let lastCycle, loadingFrame = false;

function decimals(v) {
  return Number.isInteger(v) ? 0 : Math.abs(v) < 10 ? 3 : 1;
}
function fmt(v, dec) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return v.toFixed(dec ?? decimals(v));
  if (Array.isArray(v)) return "[" + v.map((x) => fmt(x)).join(", ") + "]";
  if (typeof v === "object") return Object.entries(v).map(([k, x]) => k + ": " + fmt(x)).join(", ");
  return String(v);
}
function cell(row, text, cls, tag) {
  const c = document.createElement(tag || "td");
  c.textContent = text;
  if (cls) c.className = cls;
  row.appendChild(c);
  return c;
}
function fill(table, head, rows, emptyText) {
  table.replaceChildren();
  if (head) { const r = table.insertRow(); head.forEach(([h, cls]) => cell(r, h, cls, "th")); }
  if (!rows.length) cell(table.insertRow(), emptyText, "empty").colSpan = Math.max(1, (head || []).length);
  return rows.map(() => table.insertRow());
}
function uptime(s) {
  if (typeof s !== "number") return "–";
  const d = Math.floor(s / 86400), t = new Date(s * 1000).toISOString().substring(11, 19);
  return d ? d + " d " + t : t;
}
function renderStatus(s) {
  const st = $("state");
  st.textContent = s.state ?? "unknown";
  st.className = ["ok", "warn", "fault"].includes(s.level) ? s.level : "";  // the daemon's one rule, State.level
  $("code").textContent = s.state_code === undefined ? "" : "code " + s.state_code;
  $("message").textContent = s.message ?? "";
  $("cycle").textContent = fmt(s.cycle);
  $("fps").textContent = typeof s.fps === "number" ? s.fps.toFixed(1) : "–";
  $("uptime").textContent = uptime(s.uptime_s);
  $("version").textContent = fmt(s.version);
  const timings = Object.entries(s.timings_ms || {});
  const total = timings.reduce((a, [, ms]) => a + (Number(ms) || 0), 0);
  fill($("timings"), null, timings, "no timings yet").forEach((r, i) => {
    const [stage, ms] = timings[i];
    cell(r, stage); cell(r, Number(ms).toFixed(1), "num");
    const bar = document.createElement("div");
    bar.className = "bar";
    bar.style.width = (total ? 100 * ms / total : 0) + "%";
    cell(r, "", "barcell").appendChild(bar);
  });
  if (timings.length) { const r = $("timings").insertRow(); r.className = "total";
    cell(r, "total"); cell(r, total.toFixed(1), "num"); cell(r, ""); }
  const faults = Object.entries(s.faults || {});
  fill($("faults"), null, faults, "none").forEach((r, i) => {
    cell(r, faults[i][0]); cell(r, fmt(faults[i][1]), faults[i][1] ? "num bad" : "num");
  });
  const info = [];
  for (const key of ["camera", "markers", "model"]) {
    const v = s[key];
    if (v && typeof v === "object" && !Array.isArray(v)) {
      Object.entries(v).forEach(([k, x]) => info.push([key + " · " + k, x]));
    } else if (v !== undefined) info.push([key, v]);
  }
  fill($("info"), null, info, "–").forEach((r, i) => { cell(r, info[i][0]); cell(r, fmt(info[i][1])); });
}
function renderTable(table, rows, emptyText, markNext) {
  const cols = [];
  rows.forEach((t) => Object.keys(t).forEach((k) => { if (!cols.includes(k)) cols.push(k); }));
  // one number of decimals per column, so that 0.5 and 12 line up as 0.500 and 12.000
  const dec = cols.map((k) => Math.max(...rows.map((t) => typeof t[k] === "number" ? decimals(t[k]) : -1)));
  const head = [["#", "num"], ...cols.map((k, j) => [k, dec[j] >= 0 ? "num" : ""])];
  fill(table, rows.length ? head : null, rows, emptyText).forEach((r, i) => {
    if (markNext && i === 0) r.className = "next";
    cell(r, String(i + 1), "num");
    cols.forEach((k, j) => {
      const v = rows[i][k];
      cell(r, fmt(v, dec[j]), k === "reason" ? "bad" : typeof v === "number" ? "num" : "");
    });
  });
}
const OBJECT_KEYS = ["pickable", "reason", "reason_code"];
function without(o, keys) {
  return Object.fromEntries(Object.entries(o).filter(([k]) => !keys.includes(k)));
}
// /api/targets: the pick targets in pick order, then the objects that are not pickable, each with its reason
function renderObjects(objects) {
  const targets = objects.filter((o) => o.pickable !== false).map((o) => without(o, OBJECT_KEYS));
  const left = objects.filter((o) => o.pickable === false)
    .map((o) => ({ reason: o.reason, ...without(o, [...OBJECT_KEYS, "rank"]) }));
  renderTable($("targets"), targets, "no targets", true);
  renderTable($("rejected"), left, "none", false);
  $("rejected-count").textContent = left.length ? "(" + left.length + ")" : "";
}
function refreshFrame() {
  if (loadingFrame) return;
  loadingFrame = true;
  const next = new Image();
  next.onload = () => {
    next.id = "frame"; next.alt = "annotated frame";
    $("frame").replaceWith(next);
    $("noframe").hidden = true;
    loadingFrame = false;
  };
  next.onerror = () => { $("frame").hidden = true; $("noframe").hidden = false; loadingFrame = false; };
  next.src = "/snapshot.jpg?t=" + Date.now();
}
async function getJson(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(r.status + " " + (await r.text()).trim());
  return r.json();
}
function connection(ok, why) {
  $("conn").className = ok ? "" : "down";
  $("conn").lastChild.textContent = ok ? new Date().toTimeString().substring(0, 8) : "no data: " + why;
  document.body.classList.toggle("stale", !ok);
  if (!ok) $("state").className = "";  // a stale green badge must not look like a live one
}
async function poll() {
  try {
    const [s, objects] = await Promise.all([getJson("/api/status"), getJson("/api/targets")]);
    renderStatus(s);
    renderObjects(objects);
    if (s.cycle === undefined || s.cycle !== lastCycle) { lastCycle = s.cycle; refreshFrame(); }
    connection(true);
  } catch (e) {
    connection(false, e.message);
  } finally {
    setTimeout(poll, 1000);
  }
}
poll();
</script>
</body>
</html>
""").encode()
