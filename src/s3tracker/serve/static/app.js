// s3tracker serve: the page. One session per tab (its id lives in this script only, so two
// tabs never share one). Coordinates: video pixels, the centre of the top-left pixel at (0, 0).
"use strict";

const MARGIN = 24;          // canvas px around the frame (a click there is outside the frame)
const TRAIL = 8;            // frames of trail behind each point
const HIT = 8;              // canvas px: a click this close to a point removes it
const $ = (id) => document.getElementById(id);

const S = {
  sid: null, config: null, video: null, t: 0, queries: [], result: null, resultFolder: null,
  images: new Map(), playing: null, mode: "file", jobKey: null, drawn: [],
  live: { image: null, t: null, ids: [], points: [], width: 0, height: 0, trails: new Map(), running: false },
};

function api(path) { return `/api/s/${S.sid}${path}`; }

async function call(path, options = {}) {
  const res = await fetch(path, options);
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) throw new Error((data && data.error) || `${res.status} ${res.statusText}`);
  return data;
}

function post(path, body) {
  return call(api(path), { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body || {}) });
}

function showMessage(text, kind = "error") {
  const m = $("message");
  m.textContent = text;
  m.className = kind;
  m.hidden = !text;
}

function status(text) { $("status").textContent = text; }

function color(id) { return `hsl(${(id * 137.508) % 360}, 85%, 55%)`; }

// ------------------------------------------------------------------ layout and drawing

function frameSize() {
  if (S.mode === "live") return [S.live.width, S.live.height];
  return S.video ? [S.video.width, S.video.height] : [0, 0];
}

function layout() {
  const c = $("view"), [w, h] = frameSize();
  if (!w) return null;
  const scale = Math.min((c.width - 2 * MARGIN) / w, (c.height - 2 * MARGIN) / h);
  return { scale, ox: (c.width - w * scale) / 2, oy: (c.height - h * scale) / 2, w, h };
}

function toCanvas(x, y) {       // video px -> canvas px (pixel centres)
  const L = layout();
  return [L.ox + (x + 0.5) * L.scale, L.oy + (y + 0.5) * L.scale];
}

function toVideo(cx, cy) {      // canvas px -> video px
  const L = layout();
  return [(cx - L.ox) / L.scale - 0.5, (cy - L.oy) / L.scale - 0.5];
}

function frameImage(t) {
  if (!S.images.has(t)) {
    const img = new Image();
    img.onload = () => { if (t === S.t) draw(); };
    img.src = api(`/frame/${t}`) + `?v=${S.video.key}`;
    S.images.set(t, img);
  }
  return S.images.get(t);
}

function drawPoint(ctx, x, y, visible, id) {
  const [cx, cy] = toCanvas(x, y);
  ctx.beginPath();
  ctx.arc(cx, cy, 5, 0, 2 * Math.PI);
  ctx.strokeStyle = color(id);
  ctx.fillStyle = color(id);
  ctx.lineWidth = 2;
  if (visible) ctx.fill(); else ctx.stroke();
}

function drawTrail(ctx, pts, id) {
  if (pts.length < 2) return;
  ctx.beginPath();
  pts.forEach(([x, y], k) => { const [cx, cy] = toCanvas(x, y); if (k) ctx.lineTo(cx, cy); else ctx.moveTo(cx, cy); });
  ctx.strokeStyle = color(id);
  ctx.globalAlpha = 0.6;
  ctx.lineWidth = 1.5;
  ctx.stroke();
  ctx.globalAlpha = 1;
}

function shownResult() {        // the last result, if it belongs to the video shown
  const r = S.result;
  return r && S.mode === "file" && S.video && r.kind === "track" && r.video === S.video.key ? r : null;
}

function draw() {
  const c = $("view"), ctx = c.getContext("2d"), L = layout();
  ctx.fillStyle = "#111";
  ctx.fillRect(0, 0, c.width, c.height);
  S.drawn = [];
  if (!L) return;
  const img = S.mode === "live" ? S.live.image : frameImage(S.t);
  if (img && img.complete && img.naturalWidth) {
    ctx.imageSmoothingEnabled = L.scale < 2;
    ctx.drawImage(img, L.ox, L.oy, L.w * L.scale, L.h * L.scale);
  }
  if (S.mode === "live") drawLive(ctx); else drawFile(ctx);
  drawStrip();
}

function drawFile(ctx) {
  const r = shownResult(), t = S.t;
  if (r) {
    r.ids.forEach((id, j) => {
      const qt = Math.round(r.queries[j][0]);
      if (t < qt) return;
      const trail = [];
      for (let k = Math.max(qt, t - TRAIL); k <= t; k++) trail.push(r.tracks[k][j]);
      drawTrail(ctx, trail, id);
      const [x, y] = r.tracks[t][j], vis = r.visible[t][j];
      drawPoint(ctx, x, y, vis, id);
      S.drawn.push({ id, x, y, visible: vis });
    });
  }
  S.queries.forEach((q, k) => {          // the points placed, on their own frame: a cross
    if (q.t !== t) return;
    const [cx, cy] = toCanvas(q.x, q.y);
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(cx - 7, cy); ctx.lineTo(cx + 7, cy); ctx.moveTo(cx, cy - 7); ctx.lineTo(cx, cy + 7);
    ctx.stroke();
    ctx.fillStyle = "#fff";
    ctx.font = "11px sans-serif";
    ctx.fillText(String(k), cx + 6, cy - 6);
  });
}

function drawLive(ctx) {
  const L = S.live;
  L.ids.forEach((id, j) => {
    const [x, y, vis] = L.points[j];
    drawTrail(ctx, L.trails.get(id) || [], id);
    drawPoint(ctx, x, y, vis, id);
    S.drawn.push({ id, x, y, visible: vis });
  });
}

function drawStrip() {          // one row per point, one column per frame: filled = visible
  const c = $("strip"), ctx = c.getContext("2d"), r = shownResult();
  const n = r ? r.ids.length : 0, rowH = n ? Math.max(2, Math.min(8, Math.floor(120 / n))) : 12;
  c.height = Math.max(12, n * rowH);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, c.width, c.height);
  if (!r) return;
  const T = r.t.length, colW = c.width / T;
  r.ids.forEach((id, j) => {
    const qt = Math.round(r.queries[j][0]);
    for (let k = qt; k < T; k++) {
      ctx.fillStyle = r.visible[k][j] ? color(id) : "#ddd";
      ctx.fillRect(k * colW, j * rowH, Math.ceil(colW), rowH - (rowH > 3 ? 1 : 0));
    }
  });
  ctx.fillStyle = "#000";
  ctx.fillRect((S.t + 0.5) * colW - 1, 0, 2, c.height);
}

// ------------------------------------------------------------------ the points list

function renderPoints() {
  const ul = $("points");
  ul.innerHTML = "";
  if (S.mode === "live") {
    S.live.ids.forEach((id, j) => {
      const [x, y, vis] = S.live.points[j];
      addItem(ul, `#${id} (${x.toFixed(1)}, ${y.toFixed(1)}) ${vis ? "visible" : "hidden"}`, () => dropLive(id));
    });
    return;
  }
  S.queries.forEach((q, k) => addItem(ul, `${k}: t=${q.t} (${q.x.toFixed(1)}, ${q.y.toFixed(1)})`, () => {
    S.queries.splice(k, 1);
    renderPoints();
    draw();
  }));
}

function addItem(ul, text, remove) {
  const li = document.createElement("li"), b = document.createElement("button");
  li.textContent = text;
  b.textContent = "×";
  b.title = "remove";
  b.onclick = remove;
  li.appendChild(b);
  ul.appendChild(li);
}

// ------------------------------------------------------------------ frames and playback

function setFrame(t) {
  if (!S.video) return;
  S.t = Math.max(0, Math.min(S.video.frames - 1, t));
  $("scrub").value = S.t;
  $("frame-label").textContent = `frame ${S.t} / ${S.video.frames - 1}`;
  draw();
}

function togglePlay() {
  if (S.playing) { clearInterval(S.playing); S.playing = null; $("play").textContent = "Play"; return; }
  $("play").textContent = "Pause";
  S.playing = setInterval(() => setFrame((S.t + 1) % S.video.frames), 1000 / Math.min(S.video.fps || 25, 30));
}

function opened(video) {
  if (S.playing) togglePlay();
  S.mode = "file";
  S.video = video;
  S.images = new Map();
  S.queries = [];
  for (let t = 0; t < video.frames; t++) frameImage(t);
  $("scrub").max = video.frames - 1;
  $("scrub").disabled = $("play").disabled = false;
  status(`${video.name}: ${video.width}x${video.height}, ${video.frames} frames. Click to place points on any frame.`);
  renderPoints();
  setFrame(0);
}

// ------------------------------------------------------------------ actions

async function upload() {
  const file = $("upload").files[0];
  if (!file) { showMessage("choose a video file first"); return; }
  status(`opening ${file.name} ...`);
  try {
    opened(await call(api(`/upload?name=${encodeURIComponent(file.name)}`), { method: "POST", body: file }));
    showMessage("");
  } catch (e) { showMessage(e.message); status(S.video ? `${S.video.name} is still open.` : "No video open."); }
}

async function openPath() {
  const path = $("files").value;
  if (!path) { showMessage("no video under the served folder: upload one instead"); return; }
  status(`opening ${path} ...`);
  try { opened(await post("/open", { path })); showMessage(""); }
  catch (e) { showMessage(e.message); status(S.video ? `${S.video.name} is still open.` : "No video open."); }
}

async function track() {
  const body = { tracker: $("tracker").value, grid: parseInt($("grid").value || "0", 10) || 0, fov: $("fov").checked,
                 points: S.queries.map((q) => [q.t, q.x, q.y]) };
  try {
    if (S.mode !== "file" || !S.video) throw new Error("open a video first");
    await post("/track", body);
    showMessage("");
    status(`tracking ${body.points.length} points${body.grid ? ` and a ${body.grid}x${body.grid} grid` : ""} with ${body.tracker} ...`);
  } catch (e) { showMessage(e.message); }
}

async function startLive() {
  const source = $("source").value.trim();
  try {
    if (S.playing) togglePlay();
    await post("/live", { source, tracker: $("tracker").value, grid: parseInt($("grid").value || "0", 10) || 0,
                          fov: $("fov").checked });
    S.mode = "live";
    S.live = { image: null, t: null, ids: [], points: [], width: 0, height: 0, trails: new Map(), running: true };
    $("scrub").disabled = $("play").disabled = true;
    showMessage("");
    status(`opening ${source} ...`);
    draw();
  } catch (e) { showMessage(e.message); }
}

async function dropLive(id) {
  try { await post("/live/drop", { id }); } catch (e) { showMessage(e.message); }
}

async function clickView(ev) {
  const L = layout();
  if (!L) { showMessage(S.mode === "live" ? "wait for the first frame" : "open a video first"); return; }
  const rect = $("view").getBoundingClientRect();
  const cx = (ev.clientX - rect.left) * ($("view").width / rect.width);
  const cy = (ev.clientY - rect.top) * ($("view").height / rect.height);
  let [x, y] = toVideo(cx, cy);
  if (x < -0.5 || y < -0.5 || x > L.w - 0.5 || y > L.h - 0.5) {
    showMessage(`that click is outside the ${L.w}x${L.h} frame: click on the picture`);
    return;
  }
  x = Math.round(Math.min(Math.max(x, 0), L.w - 1) * 100) / 100;
  y = Math.round(Math.min(Math.max(y, 0), L.h - 1) * 100) / 100;
  const near = (px, py) => { const [qx, qy] = toCanvas(px, py); return Math.hypot(qx - cx, qy - cy) <= HIT; };
  if (S.mode === "live") {
    if (!S.live.running) { showMessage("the live source is not running: start it again to add points"); return; }
    const hit = S.drawn.find((p) => near(p.x, p.y));
    try {
      if (hit) await post("/live/drop", { id: hit.id });
      else await post("/live/add", { t: S.live.t, x, y });
      showMessage("");
    } catch (e) { showMessage(e.message); }
    return;
  }
  const k = S.queries.findIndex((q) => q.t === S.t && near(q.x, q.y));
  if (k >= 0) S.queries.splice(k, 1); else S.queries.push({ t: S.t, x, y });
  showMessage("");
  renderPoints();
  draw();
}

// ------------------------------------------------------------------ news from the server

async function onState(st) {
  const job = st.job;
  const bar = $("progress");
  if (job) {
    if (job.kind === "track" && job.state === "running") {
      bar.max = job.total || 1; bar.value = job.done;
      status(`tracking: frame ${job.done} of ${job.total}`);
    }
    if (job.kind === "live" && job.state === "running" && job.done) status(`live: ${job.done} frames tracked`);
    if (job.state !== "running" && S.jobKey !== `${job.kind}:${job.state}:${job.message}`) {
      S.jobKey = `${job.kind}:${job.state}:${job.message}`;
      if (job.kind === "live") { S.live.running = false; status(`live: ${job.done} frames tracked; ${job.state === "failed" ? "the source failed" : "stopped"}.`); }
      if (job.state === "failed") showMessage(job.message);
      else if (job.message) showMessage(job.message, "info");
      if (job.state === "done") { bar.value = bar.max; status("tracked: play it, scrub it, download it."); }
    }
  }
  const r = st.result;
  $("downloads").hidden = !r;
  if (r) {
    $("result-label").textContent = `${r.source}, ${r.tracker}, ${r.points} points, ${r.frames} frames`;
    for (const fmt of ["npz", "csv", "json", "queries"]) $(`dl-${fmt}`).href = api(`/download/${fmt}`) + `?r=${r.folder}`;
    if (r.folder !== S.resultFolder && !(job && job.kind === "live" && job.state === "running")) {
      S.resultFolder = r.folder;
      try { S.result = await call(api("/result")); } catch (e) { showMessage(e.message); }
      draw();
    }
  }
}

function onFrame(f) {
  if (S.mode !== "live") return;
  const L = S.live;
  L.t = f.t; L.ids = f.ids; L.points = f.points; L.width = f.width; L.height = f.height;
  f.ids.forEach((id, j) => {
    const tr = L.trails.get(id) || [];
    tr.push(f.points[j].slice(0, 2));
    if (tr.length > TRAIL + 1) tr.shift();
    L.trails.set(id, tr);
  });
  for (const id of [...L.trails.keys()]) if (!f.ids.includes(id)) L.trails.delete(id);
  const img = new Image();
  img.onload = () => { L.image = img; draw(); };
  img.src = `data:image/jpeg;base64,${f.jpeg}`;
  $("frame-label").textContent = `live frame ${f.t}`;
  renderPoints();
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${api("/ws")}`);
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "state") onState(msg);
    else if (msg.type === "frame") onFrame(msg);
  };
  ws.onclose = (ev) => {
    if (ev.code === 4404) { showMessage("this page's session is gone (the server restarted?): reload the page"); return; }
    setTimeout(connect, 1000);
  };
}

async function start() {
  try {
    S.config = await call("/api/config");
    S.sid = (await call("/api/sessions", { method: "POST" })).id;
  } catch (e) { showMessage(`cannot reach the server: ${e.message}`); return; }
  const sel = $("tracker");
  for (const name of S.config.trackers) sel.add(new Option(name, name, false, name === S.config.tracker));
  const files = $("files");
  if (!S.config.files.length) files.add(new Option("(no --root folder)", ""));
  for (const f of S.config.files) files.add(new Option(f, f));
  $("open").onclick = () => ($("upload").files.length ? upload() : openPath());
  $("upload").onchange = upload;
  $("track").onclick = track;
  $("clear").onclick = () => { S.queries = []; renderPoints(); draw(); };
  $("stop").onclick = () => post("/stop").catch((e) => showMessage(e.message));
  $("live").onclick = startLive;
  $("play").onclick = togglePlay;
  $("scrub").oninput = (ev) => setFrame(parseInt(ev.target.value, 10));
  $("view").onclick = clickView;
  connect();
  draw();
}

// for tests and the curious: the session, what is drawn, and the mapping to the canvas
window.s3 = { state: S, drawn: () => S.drawn, toCanvas, toVideo, setFrame };
start();
