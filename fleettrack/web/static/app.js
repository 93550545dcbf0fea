// fleettrack live view: hand-written, no libraries, every asset from this server.
// Frames arrive over the WebSocket (/ws); this script keeps a copy of the view's
// state, draws the map (SVG), the close-up of the estimates with their 95 %
// ellipses (SVG), the per-follower table and the error time series (canvas),
// and sends fault commands and replay controls back.
"use strict";

const S = {
  mode: "live", uavs: new Map(), truth: [], truthV: [0, 0], links: [], marks: {},
  faults: [], commands: [], notices: [], sim: null, broker: null, replay: null,
  series: new Map(), cmdTimes: new Map(), connected: false, n: 0,
};
// figures for tests and benchmarks (read with JavaScript from the driver)
const stats = { frames: 0, renders: 0, renderMs: 0, bytes: 0, lat: [], connects: 0, errors: [] };
window.ftStats = stats;
window.ftState = S;

const $ = (id) => document.getElementById(id);
const SVGNS = "http://www.w3.org/2000/svg";
const SERIES_KEEP = 1200;
const SERIES_SPAN_S = 60;
let ws = null;
let retry = 500;
let renderQueued = false;
let lastSeries = -1e9;
let lastTable = -1e9;
const TRACK_DRAWN = 600;  // truth points drawn (the newest): the map shows the formation

function colour(uav) {
  const n = Math.max(S.n, 8);
  return `hsl(${Math.round(((uav - 1) * 360) / n)}, 70%, 45%)`;
}
function fmt(v, d = 2) { return v === null || v === undefined ? "-" : v.toFixed(d); }
function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]); }

// -------------------------------------------------------------------- connection

function connect() {
  // the run's token, which the server put in this page: /ws wants it (a page of another
  // origin cannot read ours, so it cannot send it)
  const token = document.querySelector('meta[name="ft-token"]').content;
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws` +
    `?token=${encodeURIComponent(token)}`;
  ws = new WebSocket(url);
  ws.onopen = () => {
    S.connected = true; retry = 500; stats.connects += 1;
    setStatus("conn", "connected", "ok");
  };
  ws.onmessage = (ev) => {
    stats.bytes += ev.data.length;
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") hello(msg);
    else if (msg.type === "frame") frame(msg);
    else if (msg.type === "error") { stats.errors.push(msg.text); notice(msg.text); }
  };
  ws.onclose = () => {
    const was = S.connected;
    S.connected = false;
    setStatus("conn", was ? "web server lost, reconnecting…" : "no web server, retrying…", "bad");
    setTimeout(connect, retry);
    retry = Math.min(5000, retry * 2);
  };
}

function send(obj) {
  if (!ws || ws.readyState !== WebSocket.OPEN) { notice("not connected: command not sent"); return false; }
  ws.send(JSON.stringify(obj));
  return true;
}

function setStatus(id, text, cls) { const el = $(id); el.textContent = text; el.className = cls; }
function notice(text) { $("notice").textContent = text; }

function hello(msg) {
  S.mode = msg.mode;
  $("mode").textContent = msg.mode === "replay" ? "replay" : "live";
  $("fleet").textContent = msg.fleet;
  $("replaybar").hidden = msg.mode !== "replay";
  $("faultbox").disabled = msg.mode === "replay";
}

// -------------------------------------------------------------------- frames

function frame(f) {
  stats.frames += 1;
  const nowS = Date.now() / 1000;
  if (f.reset) { S.uavs.clear(); S.truth = []; S.series.clear(); }
  for (const u of f.uavs) {
    S.uavs.set(u.uav, u);
    if (u.sent && !f.full) stats.lat.push(nowS - u.sent);
    let s = S.series.get(u.uav);
    if (!s) { s = []; S.series.set(u.uav, s); }
    for (const p of u.series) if (!s.length || p[0] > s[s.length - 1][0]) s.push(p);
    if (s.length > SERIES_KEEP) s.splice(0, s.length - SERIES_KEEP);
  }
  if (stats.lat.length > 20000) stats.lat.splice(0, 10000);
  for (const p of f.truth) S.truth.push(p);
  if (S.truth.length > 4000) S.truth.splice(0, S.truth.length - 4000);
  S.truthV = f.truth_v;
  S.links = f.links;
  S.marks = f.marks;
  if ("faults" in f) {
    S.faults = f.faults; S.sim = f.sim; S.broker = f.broker; S.notices = f.notices;
    S.commands = f.commands; S.n = f.n;
  }
  if (f.replay) S.replay = f.replay;
  for (const c of S.commands) {
    const t = S.cmdTimes.get(c.id);
    if (!t) continue;
    if (c.ok !== null && t.ack === undefined) t.ack = performance.now();
    if (c.flagged && t.flag === undefined) t.flag = performance.now();
  }
  if (!renderQueued) { renderQueued = true; requestAnimationFrame(render); }
}

// -------------------------------------------------------------------- drawing

function render() {
  renderQueued = false;
  const t0 = performance.now();
  header();
  drawMap();
  drawInset();
  if (t0 - lastTable > 250) { table(); lastTable = t0; }  // numbers read at 4 Hz are enough
  commands();
  if (t0 - lastSeries > 200) { drawSeries(); lastSeries = t0; }  // the slow part, at 5 Hz
  replayBar();
  stats.renders += 1;
  stats.renderMs += performance.now() - t0;
  if (ws && ws.readyState === WebSocket.OPEN) ws.send('{"type":"ready"}');  // drawn: next frame
}

function header() {
  const b = S.broker;
  if (S.mode === "replay") setStatus("broker", "recorded run", "ok");
  else setStatus("broker", b === null ? "broker ?" : b ? "broker connected" : "broker lost, reconnecting…",
    b === null ? "warn" : b ? "ok" : "bad");
  setStatus("sim", S.sim === null ? "simulator ?" : S.sim ? "simulator online" : "simulator offline",
    S.sim === null ? "warn" : S.sim ? "ok" : "bad");
  let t = null;
  for (const u of S.uavs.values()) if (u.t !== null && (t === null || u.t > t)) t = u.t;
  $("simt").textContent = t === null ? "-" : t.toFixed(1);
  $("count").textContent = `${S.uavs.size} followers`;
  const ul = $("notices");
  const items = S.notices.slice(-6).reverse().map(([ts, text]) =>
    `<li>${new Date(ts * 1000).toLocaleTimeString()} ${esc(text)}</li>`).join("");
  if (ul.innerHTML !== items) ul.innerHTML = items;
  if (S.notices.length) $("notice").textContent = S.notices[S.notices.length - 1][1];
}

function where(u) { return u.pos || u.x; }

function niceLength(maxM) {
  const p = Math.pow(10, Math.floor(Math.log10(maxM)));
  for (const m of [5, 2, 1]) if (m * p <= maxM) return m * p;
  return p;
}

function frameOf(svg, points, minSpan) {
  const w = svg.clientWidth || 600, h = svg.clientHeight || 400;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const [x, y] of points) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  if (!isFinite(x0)) { x0 = -minSpan / 2; x1 = minSpan / 2; y0 = -minSpan / 2; y1 = minSpan / 2; }
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const span = Math.max(minSpan, (x1 - x0) * 1.25, ((y1 - y0) * 1.25 * w) / h);
  const k = w / span;  // pixels per metre
  return { w, h, k, px: (x) => w / 2 + (x - cx) * k, py: (y) => h / 2 - (y - cy) * k };
}

function scaleBar(T, label) {
  const m = niceLength((T.w * 0.25) / T.k);
  const len = m * T.k, x = 12, y = T.h - 14;
  return `<g class="scale"><line class="scalebar" x1="${x}" y1="${y}" x2="${x + len}" y2="${y}"/>` +
    `<line class="scalebar" x1="${x}" y1="${y - 4}" x2="${x}" y2="${y + 4}"/>` +
    `<line class="scalebar" x1="${x + len}" y1="${y - 4}" x2="${x + len}" y2="${y + 4}"/>` +
    `<text x="${x + len + 6}" y="${y + 4}" id="${label}">${m} m</text></g>`;
}

function drawMap() {
  const svg = $("map");
  const pts = [];
  const lastTruth = S.truth.length ? S.truth[S.truth.length - 1] : null;
  if (lastTruth) pts.push([lastTruth[1], lastTruth[2]]);
  for (const u of S.uavs.values()) {
    if (u.pos) pts.push(u.pos);
    if (u.slot) pts.push(u.slot);
    if (u.x && u.x.length >= 2) pts.push(u.x);
    for (const t of u.tracks || []) pts.push([t[1], t[2]]);
  }
  const T = frameOf(svg, pts, 40);
  const out = [];
  if (S.truth.length > 1) {
    let d = "";
    for (let i = Math.max(0, S.truth.length - TRACK_DRAWN); i < S.truth.length; i++) d += `${T.px(S.truth[i][1]).toFixed(1)},${T.py(S.truth[i][2]).toFixed(1)} `;
    out.push(`<polyline class="truth" points="${d}"/>`);
  }
  for (const l of S.links) {
    const a = S.uavs.get(l.a), b = S.uavs.get(l.b);
    if (!a || !b || !where(a) || !where(b)) continue;
    const pa = where(a), pb = where(b);
    const cls = "link" + (l.cut ? " cut" : "") + (l.flagged ? " flagged" : "");
    out.push(`<line class="${cls}" data-a="${l.a}" data-b="${l.b}" x1="${T.px(pa[0])}" y1="${T.py(pa[1])}" x2="${T.px(pb[0])}" y2="${T.py(pb[1])}"/>`);
  }
  for (const u of S.uavs.values()) {
    const c = colour(u.uav);
    if (u.slot) {
      const sx = T.px(u.slot[0]), sy = T.py(u.slot[1]);
      if (u.pos) out.push(`<line class="toslot" x1="${T.px(u.pos[0])}" y1="${T.py(u.pos[1])}" x2="${sx}" y2="${sy}"/>`);
      out.push(`<rect class="slot" data-uav="${u.uav}" x="${sx - 5}" y="${sy - 5}" width="10" height="10"/>`);
    }
    if (u.tracks) {  // many targets: each fused track, its fleet id beside it
      for (const [id, e, n] of u.tracks) {
        const tx = T.px(e), ty = T.py(n);
        out.push(`<g class="track" data-uav="${u.uav}" data-id="${id}"><path d="M${tx - 3},${ty - 3}l6,6M${tx - 3},${ty + 3}l6,-6" stroke="${c}" stroke-width="1.5"/>` +
          (u.uav === 1 ? `<text class="label" x="${tx + 5}" y="${ty - 5}">${id % 1000000}</text>` : "") + `</g>`);
      }
    } else if (u.x && u.x.length >= 2) {
      const ex = T.px(u.x[0]), ey = T.py(u.x[1]);
      out.push(`<path class="est" d="M${ex - 4},${ey}h8M${ex},${ey - 4}v8" stroke="${c}" stroke-width="2"/>`);
    }
  }
  if (lastTruth) out.push(`<circle class="target" cx="${T.px(lastTruth[1])}" cy="${T.py(lastTruth[2])}" r="5"/>`);
  for (const u of S.uavs.values()) {
    const p = where(u);
    if (!p) continue;
    const x = T.px(p[0]), y = T.py(p[1]);
    const marks = S.marks[u.uav] || [];
    const cls = "vehicle" + (marks.length ? " fault" : "") + (u.online === false ? " offline" : "");
    out.push(`<g class="follower" data-uav="${u.uav}"><circle class="${cls}" cx="${x}" cy="${y}" r="8" fill="${colour(u.uav)}"/>` +
      `<text class="label" x="${x + 10}" y="${y - 8}">${u.uav}</text>` +
      (marks.length ? `<text class="mark" x="${x + 10}" y="${y + 12}">${esc(marks.join(", "))}</text>` : "") + `</g>`);
  }
  out.push(scaleBar(T, "scale-map"));
  out.push(`<text x="${T.w - 150}" y="${T.h - 10}" fill="#4a5566">metres E / N of home</text>`);
  svg.innerHTML = out.join("");
}

function drawInset() {
  const svg = $("inset");
  const lastTruth = S.truth.length ? S.truth[S.truth.length - 1] : null;
  const centre = lastTruth ? [lastTruth[1], lastTruth[2]] : null;
  const pts = [];
  let t = null;
  for (const u of S.uavs.values()) if (u.t !== null && (t === null || u.t > t)) t = u.t;
  // the truth at the estimates' time (moved on by its velocity)
  const truth = centre && lastTruth && t !== null
    ? [centre[0] + S.truthV[0] * (t - lastTruth[0]), centre[1] + S.truthV[1] * (t - lastTruth[0])] : centre;
  for (const u of S.uavs.values()) {
    if (!u.x || u.x.length < 2) continue;
    const r = u.ell ? u.ell[0] : 0;
    pts.push([u.x[0] - r, u.x[1] - r], [u.x[0] + r, u.x[1] + r]);
  }
  if (truth) pts.push(truth);
  const T = frameOf(svg, pts, 2);
  const out = [`<text x="6" y="14" fill="#4a5566">estimates, 95 % ellipses</text>`];
  for (const u of S.uavs.values()) {
    if (!u.x || u.x.length < 2) continue;
    const c = colour(u.uav);
    const x = T.px(u.x[0]), y = T.py(u.x[1]);
    if (u.ell) {
      const deg = (-u.ell[2] * 180) / Math.PI;
      out.push(`<ellipse class="ell" data-uav="${u.uav}" cx="${x}" cy="${y}" rx="${Math.max(0.5, u.ell[0] * T.k)}" ry="${Math.max(0.5, u.ell[1] * T.k)}" transform="rotate(${deg} ${x} ${y})" stroke="${c}" fill="${c}"/>`);
    }
    out.push(`<circle cx="${x}" cy="${y}" r="2.5" fill="${c}"/><text x="${x + 4}" y="${y - 3}" fill="${c}">${u.uav}</text>`);
  }
  if (truth) out.push(`<path d="M${T.px(truth[0]) - 6},${T.py(truth[1])}h12M${T.px(truth[0])},${T.py(truth[1]) - 6}v12" stroke="#111" stroke-width="2"/>`);
  out.push(scaleBar(T, "scale-inset"));
  svg.innerHTML = out.join("");
}

function table() {
  const body = document.querySelector("#followers tbody");
  const now = Date.now() / 1000;
  const rows = [];
  for (const id of [...S.uavs.keys()].sort((a, b) => a - b)) {
    const u = S.uavs.get(id);
    const marks = S.marks[id] || [];
    const verdicts = marks.length ? marks.map((m) => `<span class="v">${esc(m)}</span>`).join("")
      : `<span class="okv">ok</span>`;
    const age = u.last ? Math.max(0, now - u.last) : null;
    rows.push(`<tr data-uav="${id}" class="${u.online === false ? "offline" : ""}">` +
      `<td><span class="swatch" style="background:${colour(id)}"></span>${id}${u.online === false ? " off" : ""}</td>` +
      `<td class="err">${fmt(u.err)}</td><td class="rmse">${fmt(u.rmse)}</td>` +
      `<td class="nees" title="mean ${fmt(u.nees_mean)}">${fmt(u.nees)}</td>` +
      `<td class="verdicts">${verdicts}</td><td class="age">${fmt(age, 1)}</td></tr>`);
  }
  body.innerHTML = rows.join("");
  const sel = $("f-uav");
  if (sel.options.length !== S.uavs.size) {
    const keep = sel.value;
    sel.innerHTML = [...S.uavs.keys()].sort((a, b) => a - b).map((i) => `<option>${i}</option>`).join("");
    if (keep) sel.value = keep;
    peers();
  }
  const active = S.faults.map((f) => `${f.kind.toUpperCase()} ${f.uav ?? ""}${f.peer ? "-" + f.peer : ""}`);
  $("active").textContent = `faults active: ${active.join(", ") || "none"}`;
}

function peers() {
  const u = S.uavs.get(Number($("f-uav").value));
  const sel = $("f-peer");
  const keep = sel.value;
  const nbrs = u && u.nbrs.length ? u.nbrs : [...S.uavs.keys()].filter((i) => i !== (u && u.uav));
  sel.innerHTML = nbrs.map((i) => `<option>${i}</option>`).join("");
  if (nbrs.includes(Number(keep))) sel.value = keep;
}

function commands() {
  const items = S.commands.slice(-8).reverse().map((c) => {
    const t = S.cmdTimes.get(c.id);
    let state, cls;
    if (c.ok === null) { state = "waiting for the simulator…"; cls = "pending"; }
    else if (!c.ok) { state = `rejected: ${c.error || "?"}`; cls = "failed"; }
    else {
      const ackMs = t && t.ack !== undefined ? t.ack - t.clicked : (c.ack - c.sent) * 1000;
      state = `acknowledged in ${ackMs.toFixed(0)} ms`;
      if (c.flagged) {
        const flagMs = t && t.flag !== undefined ? t.flag - t.clicked : (c.flagged - c.sent) * 1000;
        state += `, flagged in ${flagMs.toFixed(0)} ms`;
      }
      cls = "acked";
    }
    return `<li data-id="${esc(c.id)}" class="${cls}">${esc(c.text)}: ${esc(state)}</li>`;
  }).join("");
  const ul = $("cmdlog");
  if (ul.innerHTML !== items) ul.innerHTML = items;
}

function drawSeries() {
  const cv = $("series");
  const w = cv.clientWidth || 1200, h = cv.clientHeight || 170;
  if (cv.width !== w) cv.width = w;
  if (cv.height !== h) cv.height = h;
  const g = cv.getContext("2d");
  g.clearRect(0, 0, w, h);
  let tMax = -Infinity;
  for (const s of S.series.values()) if (s.length) tMax = Math.max(tMax, s[s.length - 1][0]);
  if (!isFinite(tMax)) return;
  let tMin = Infinity;
  for (const s of S.series.values()) if (s.length) tMin = Math.min(tMin, s[0][0]);
  const t0 = Math.max(tMax - SERIES_SPAN_S, tMin);
  const vals = [];
  for (const s of S.series.values()) for (const p of s) if (p[0] >= t0) vals.push(p[1]);
  vals.sort((a, b) => a - b);
  const yMax = Math.max(0.5, vals.length ? vals[Math.floor(vals.length * 0.99)] * 1.15 : 1);
  const L = 44, B = 18;
  const px = (t) => L + ((t - t0) / SERIES_SPAN_S) * (w - L - 6);
  const py = (v) => h - B - (Math.min(v, yMax) / yMax) * (h - B - 6);
  g.strokeStyle = "#cfd5de"; g.fillStyle = "#4a5566"; g.font = "11px system-ui"; g.lineWidth = 1;
  const yStep = niceLength(yMax / 2);
  for (let v = 0; v <= yMax; v += yStep) {
    g.beginPath(); g.moveTo(L, py(v)); g.lineTo(w - 6, py(v)); g.stroke();
    g.fillText(`${+v.toFixed(2)}`, 4, py(v) + 4);
  }
  for (let t = Math.ceil(t0 / 10) * 10; t <= tMax; t += 10) g.fillText(`${t} s`, px(t) - 8, h - 4);
  for (const [id, s] of S.series) {
    g.strokeStyle = colour(id); g.lineWidth = 1.5; g.beginPath();
    let first = true;
    for (const p of s) {
      if (p[0] < t0) continue;
      if (first) { g.moveTo(px(p[0]), py(p[1])); first = false; } else g.lineTo(px(p[0]), py(p[1]));
    }
    g.stroke();
  }
}

function replayBar() {
  const r = S.replay;
  if (!r) return;
  const slider = $("rp-slider");
  slider.max = r.t_end.toFixed(1);
  if (document.activeElement !== slider) slider.value = r.t.toFixed(1);
  $("rp-time").textContent = `${r.t.toFixed(1)} / ${r.t_end.toFixed(1)} s${r.playing ? "" : " (paused)"}`;
}

// -------------------------------------------------------------------- controls

function inject(req) {
  const cid = Math.random().toString(16).slice(2, 14) + Date.now().toString(16).slice(-4);
  S.cmdTimes.set(cid, { clicked: performance.now() });
  send({ type: "inject", cid, ...req });
}

function selected() { return { uav: Number($("f-uav").value), peer: Number($("f-peer").value) }; }

$("f-uav").addEventListener("change", peers);
$("btn-loc").addEventListener("click", () => inject({ action: "inject", kind: "loc", uav: selected().uav }));
$("btn-cn").addEventListener("click", () => inject({ action: "inject", kind: "cn", ...selected() }));
$("btn-bias").addEventListener("click", () => inject({ action: "inject", kind: "bias", uav: selected().uav, x: Number($("f-x").value) }));
$("btn-clear").addEventListener("click", () => inject({ action: "clear", kind: "all" }));
$("rp-play").addEventListener("click", () => send({ type: "replay", action: "play" }));
$("rp-pause").addEventListener("click", () => send({ type: "replay", action: "pause" }));
$("rp-speed").addEventListener("change", (e) => send({ type: "replay", action: "speed", value: Number(e.target.value) }));
$("rp-slider").addEventListener("change", (e) => send({ type: "replay", action: "seek", value: Number(e.target.value) }));
setInterval(() => { if (S.connected) { table(); lastTable = performance.now(); } }, 500);  // ages move on

connect();
