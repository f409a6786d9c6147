// markeredit studio: the page. Plain JavaScript, no build step; it talks to the studio's
// JSON API with the token it was opened with. Frame coordinates follow docs/formats.md: pixel
// centres at integers, so a pixel's edges are at +-0.5.
"use strict";

const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const view = $("view"), ctx = view.getContext("2d"), loupe = $("loupe"), lctx = loupe.getContext("2d");
const GRAB = 10;          // canvas pixels: how near a corner a press takes it
let info = null;          // the video and the session's state (GET /api/state)
let frame = 0, image = new Image(), preview = "";
let keyframe = 0, corners = [];   // the marker's corners on the keyframe, frame pixels
let fixes = {};           // frame -> corners placed by hand
let track = {};           // frame -> {corners, homography} from the last track
let drag = null, box = null, polling = null;

async function api(path, options = {}) {
  const r = await fetch(path, { ...options, headers: { "X-Token": token, ...(options.headers || {}) } });
  const kind = r.headers.get("Content-Type") || "";
  const body = kind.startsWith("application/json") ? await r.json() : await r.blob();
  if (!r.ok) throw new Error(body.error || r.statusText);
  return body;
}

function say(text) { $("status").textContent = text; }
function fail(e) { $("error").textContent = e.message || String(e); }
function ok() { $("error").textContent = ""; }

// --- coordinates: canvas <-> frame pixels ----------------------------------------------
function scale() { return view.width / info.width; }
function toFrame(ev) {
  const r = view.getBoundingClientRect(), s = view.width / r.width;
  return [(ev.clientX - r.left) * s / scale() - 0.5, (ev.clientY - r.top) * s / scale() - 0.5];
}
function toCanvas(p) { return [(p[0] + 0.5) * scale(), (p[1] + 0.5) * scale()]; }

// --- drawing ----------------------------------------------------------------------------
function outline(pts, colour, handles) {
  if (!pts || pts.length === 0) return;
  ctx.strokeStyle = colour; ctx.lineWidth = 2; ctx.beginPath();
  pts.forEach((p, k) => { const [x, y] = toCanvas(p); k ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  if (pts.length === 4) ctx.closePath();
  ctx.stroke();
  if (handles) pts.forEach((p, k) => {
    const [x, y] = toCanvas(p);
    ctx.fillStyle = colour; ctx.fillRect(x - 4, y - 4, 8, 8);
    ctx.font = "bold 12px sans-serif"; ctx.lineWidth = 3; ctx.strokeStyle = "#000";
    const label = ["TL", "TR", "BR", "BL"][k];
    ctx.strokeText(label, x + 6, y - 6); ctx.fillText(label, x + 6, y - 6);
    ctx.lineWidth = 2;
  });
}

function shownCorners() {
  if (frame === keyframe) return corners;
  if (fixes[frame]) return fixes[frame];
  const t = track[frame];
  return t ? t.corners : null;
}

function draw() {
  if (!info) return;
  ctx.clearRect(0, 0, view.width, view.height);
  if (image.complete && image.naturalWidth) ctx.drawImage(image, 0, 0, view.width, view.height);
  const pts = shownCorners();
  const colour = frame === keyframe ? "#ffd54f" : fixes[frame] ? "#ff7043" : "#69f0ae";
  outline(pts, colour, true);
  if (box) outline(box, "#ffd54f", false);
  $("frame-no").textContent = frame;
  $("slider").value = frame;
  $("key-note").textContent = frame === keyframe ? "(the keyframe)" : `keyframe ${keyframe}`;
  $("fixes").textContent = Object.keys(fixes).length ? Object.keys(fixes).join(", ") : "none";
}

function magnify(ev) {
  const [x, y] = toFrame(ev);
  if (!image.naturalWidth) return;
  loupe.style.display = "block";
  lctx.imageSmoothingEnabled = false;
  const half = 10;   // frame pixels each side: 8x
  lctx.drawImage(image, x + 0.5 - half, y + 0.5 - half, 2 * half, 2 * half, 0, 0, loupe.width, loupe.height);
  lctx.strokeStyle = "#ffd54f"; lctx.beginPath();
  lctx.moveTo(loupe.width / 2, 0); lctx.lineTo(loupe.width / 2, loupe.height);
  lctx.moveTo(0, loupe.height / 2); lctx.lineTo(loupe.width, loupe.height / 2); lctx.stroke();
}

// the frame as large as the page has room for, whole, in its own aspect
function fit() {
  if (!info) return;
  const s = Math.min($("stage").clientWidth / info.width, (window.innerHeight - 70) / info.height);
  view.style.width = `${info.width * s}px`;
  view.style.height = `${info.height * s}px`;
}
window.addEventListener("resize", fit);

// --- frames -----------------------------------------------------------------------------
function show(i) {
  if (!info) return;
  frame = Math.max(0, Math.min(info.frames - 1, i));
  const path = preview && track[frame] ? `api/preview/${preview}/${frame}` : `api/frame/${frame}`;
  api(path).then((blob) => {
    const next = new Image();
    next.onload = () => { image = next; draw(); };
    next.src = URL.createObjectURL(blob);
    ok();
  }).catch((e) => {
    if (/not decoded yet/.test(e.message)) setTimeout(() => { if (frame === i || frame === Math.max(0, Math.min(info.frames - 1, i))) show(frame); }, 300);
    else fail(e);
    draw();
  });
  draw();
}

// --- editing the corners ----------------------------------------------------------------
function nearest(pts, ev) {
  if (!pts) return -1;
  const r = view.getBoundingClientRect(), s = view.width / r.width;
  const cx = (ev.clientX - r.left) * s, cy = (ev.clientY - r.top) * s;
  let best = -1, dist = GRAB * s;
  pts.forEach((p, k) => { const [x, y] = toCanvas(p); const d = Math.hypot(x - cx, y - cy); if (d < dist) { dist = d; best = k; } });
  return best;
}

view.addEventListener("mousedown", (ev) => {
  if (!info) return;
  const pts = shownCorners();
  const k = nearest(pts, ev);
  if (k >= 0 && (frame === keyframe || pts)) {
    if (frame !== keyframe && !fixes[frame]) fixes[frame] = pts.map((p) => p.slice());
    drag = { k };
  } else if (frame === keyframe && corners.length < 4) {
    // a click adds the next corner; a drag from none draws a box
    box = null; drag = { start: toFrame(ev), moved: false, box: corners.length === 0 };
  }
});
view.addEventListener("mousemove", (ev) => {
  if (!info) return;
  magnify(ev);
  if (!drag) return;
  const p = toFrame(ev);
  if (drag.k !== undefined) {
    const pts = frame === keyframe ? corners : fixes[frame];
    pts[drag.k] = p;
  } else {
    const [x0, y0] = drag.start;
    if (Math.hypot(p[0] - x0, p[1] - y0) > 4) drag.moved = true;
    if (drag.box && drag.moved) box = [[x0, y0], [p[0], y0], [p[0], p[1]], [x0, p[1]]];
  }
  draw();
});
view.addEventListener("mouseleave", () => { loupe.style.display = "none"; });
window.addEventListener("mouseup", (ev) => {
  if (!drag) return;
  if (drag.k === undefined) {
    if (drag.moved && box) {
      const xs = box.map((p) => p[0]), ys = box.map((p) => p[1]);
      const [l, r, t, b] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
      corners = [[l, t], [r, t], [r, b], [l, b]];
    } else if (!drag.moved && corners.length < 4) {
      corners.push(drag.start);
    }
    box = null;
    say(corners.length === 4 ? "4 corners: press Track" : `${corners.length} of 4 corners`);
  }
  drag = null;
  draw();
});
// --- keys and controls ------------------------------------------------------------------
document.addEventListener("keydown", (ev) => {
  if (ev.target.tagName === "INPUT" && ev.target.type !== "range") return;
  const step = ev.shiftKey ? 10 : 1;
  if (ev.key === "ArrowRight") { show(frame + step); ev.preventDefault(); }
  if (ev.key === "ArrowLeft") { show(frame - step); ev.preventDefault(); }
});
$("slider").addEventListener("input", (ev) => show(parseInt(ev.target.value, 10)));
$("set-key").addEventListener("click", () => {
  if ((corners.length || Object.keys(fixes).length) && !confirm("Start again on this frame? Its corners and the fixes are dropped.")) return;
  keyframe = frame; corners = []; fixes = {}; track = {}; say("click the marker's 4 corners"); draw();
});
$("clear").addEventListener("click", () => { if (frame === keyframe) corners = []; else delete fixes[frame]; draw(); });
$("clear-fixes").addEventListener("click", () => { fixes = {}; draw(); });
$("preview").addEventListener("change", (ev) => { preview = ev.target.value; show(frame); });

$("track").addEventListener("click", async () => {
  if (corners.length !== 4) { fail(new Error("place the marker's 4 corners on the keyframe first")); return; }
  const body = { keyframe, corners, fixes: Object.entries(fixes).map(([f, c]) => ({ frame: parseInt(f, 10), corners: c })) };
  try { await api("api/track", { method: "POST", body: JSON.stringify(body) }); ok(); watch(); } catch (e) { fail(e); }
});
async function exportAll(replace) {
  const r = await fetch("api/export", { method: "POST", headers: { "X-Token": token }, body: JSON.stringify({ replace }) });
  const body = await r.json();
  if (r.status === 409 && !replace) {
    if (confirm(`${body.error}. Replace them?`)) return exportAll(true);
    return;
  }
  if (!r.ok) throw new Error(body.error || r.statusText);
  ok(); watch();
}
$("export").addEventListener("click", () => exportAll(false).catch(fail));
$("save").addEventListener("click", async () => {
  try { const r = await api("api/project", { method: "POST", body: "{}" }); say(`saved ${r.file}`); ok(); } catch (e) { fail(e); }
});
for (const kind of ["ad", "edit"]) {
  $(kind).addEventListener("change", async (ev) => {
    const file = ev.target.files[0];
    if (!file) return;
    try {
      const r = await api(`api/upload/${kind}?name=${encodeURIComponent(file.name)}`, { method: "POST", body: file });
      say(`loaded ${r.name}`); ok(); show(frame);
    } catch (e) { fail(e); }
  });
}

// --- the running job --------------------------------------------------------------------
async function refresh() {
  const s = await api("api/state");
  info = s;
  track = {};
  for (const [k, v] of Object.entries(s.track)) if (v) track[parseInt(k, 10)] = v;
  const job = s.job;
  if (job) {
    $("progress").max = job.total; $("progress").value = job.done;
    say(job.finished ? (job.error ? `${job.kind} failed` : `${job.kind} done`) : `${job.kind}: ${job.done} of ${job.total}`);
    if (job.error) fail(new Error(job.error));
    $("files").innerHTML = "";
    for (const name of job.files || []) {
      const li = document.createElement("li"), a = document.createElement("a");
      a.href = `files/${encodeURIComponent(name)}?token=${encodeURIComponent(token)}`; a.textContent = name; a.target = "_blank";
      li.appendChild(a); $("files").appendChild(li);
    }
  }
  draw();
  return job;
}
function watch() {
  clearInterval(polling);
  polling = setInterval(async () => {
    try { const job = await refresh(); if (!job || job.finished) { clearInterval(polling); show(frame); } } catch (e) { fail(e); clearInterval(polling); }
  }, 300);
}

async function start() {
  try {
    const s = await refresh();
    $("video").textContent = info.video;
    $("frames").textContent = info.frames;
    $("slider").max = info.frames - 1;
    view.width = info.width; view.height = info.height;
    fit();
    const p = info.project;
    keyframe = p.keyframe || 0;
    corners = p.corners ? p.corners.map((c) => c.slice()) : [];
    for (const f of p.fixes || []) fixes[f.frame] = f.corners;
    show(keyframe);
    if (s && !s.finished) watch();
  } catch (e) { fail(e); }
}
start();
