// vip's viewer and teleoperation page. Plain JavaScript, no libraries, nothing fetched from
// outside the server: it works offline. State the browser tests read is on `window.vip`.
"use strict";

const COLORS = ["#5aa9ff", "#ff8c5a", "#3ecf8e", "#e3b0ff", "#ffd166", "#ff6b9a", "#7ee0e0",
  "#c0c66a", "#a0a8ff", "#ffb0b0", "#8fd18f", "#d0a070"];
const STAGE_COLORS = ["#ffb648", "#41d9ff", "#ff6bd6"];

const vip = window.vip = {
  mode: null, session: 0, sources: [], source: null,
  episodes: [], episode: null, t: 0, length: 0, playing: false,
  showFlows: true, showBoxes: true, drawn: 0, lastError: null,
  teleop: null,
};

const $ = (sel, root = document) => root.querySelector(sel);
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v !== false && v != null) e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c != null) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const clamp = (x, lo, hi) => Math.max(lo, Math.min(hi, x));

function toast(msg, kind = "error") {
  const t = $("#toast");
  t.textContent = msg;
  t.className = kind === "error" ? "" : "info";
  t.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.hidden = true; }, kind === "error" ? 6000 : 2500);
  if (kind === "error") vip.lastError = msg;
}

async function api(path, options) {
  const r = await fetch(path, options);
  if (!r.ok) {
    const text = (await r.text()).trim() || r.statusText;
    throw new Error(text);
  }
  const type = r.headers.get("content-type") || "";
  return type.includes("json") ? r.json() : r.text();
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = async () => {
      let msg = "cannot load " + url;
      try { const r = await fetch(url); if (!r.ok) msg = (await r.text()).trim(); } catch (_) { }
      reject(new Error(msg));
    };
    img.src = url;
  });
}

// ---------------------------------------------------------------------------------------
// Start

async function start() {
  const info = await api("api/info");
  vip.mode = info.mode;
  vip.session = info.session;
  vip.sources = info.sources;
  document.addEventListener("keydown", onKey);
  document.addEventListener("keyup", onKeyUp);
  $("#help-button").addEventListener("click", () => { $("#help").hidden = !$("#help").hidden; });
  if (info.mode === "teleop") {
    $("#sidebar").hidden = true;
    startTeleop(info.teleop);
    return;
  }
  const list = $("#sources");
  list.replaceChildren(el("h3", {}, "Folders"),
    ...info.sources.map((s) => el("div", {
      class: "item", "data-source": s.id, onclick: () => openSource(s.id),
    }, el("span", { class: "name", title: s.path }, s.name), el("span", { class: `badge ${s.kind}` }, s.kind))));
  setHelp(VIEW_KEYS);
  const first = new URLSearchParams(location.hash.slice(1)).get("source");
  openSource(first != null ? +first : (info.sources[0] ? info.sources[0].id : 0));
}

function mark(root, attr, value) {
  for (const e of root.querySelectorAll(`[${attr}]`)) e.classList.toggle("active", e.getAttribute(attr) === String(value));
}

async function openSource(id) {
  const s = vip.sources.find((x) => x.id === id);
  if (!s) return;
  stopPlaying();
  clearInterval(vip.poll);
  vip.source = s;
  vip.episode = null;
  mark($("#sources"), "data-source", id);
  $("#where").textContent = s.path;
  $("#episodes").replaceChildren();
  $("#main").replaceChildren(el("p", { class: "muted" }, "Loading…"));
  history.replaceState(null, "", `#source=${id}`);
  try {
    if (s.kind === "dataset") await openDataset(s);
    else if (s.kind === "run") await openRun(s);
    else if (s.kind === "eval") await openEval(s);
    else await openExperiment(s);
  } catch (e) {
    $("#main").replaceChildren(el("p", { class: "fail" }, e.message));
    toast(e.message);
  }
}

// ---------------------------------------------------------------------------------------
// Datasets

async function openDataset(s) {
  const d = await api(`api/sources/${s.id}/episodes`);
  vip.episodes = d.episodes;
  $("#episodes").replaceChildren(el("h3", {}, `${d.episodes.length} episodes · ${d.total_frames} frames · ${d.fps} fps`),
    ...d.episodes.map((e) => el("div", {
      class: "item", "data-episode": e.position, onclick: () => openEpisode(e.position),
    },
    el("span", { class: "meta" }, `#${e.index}`),
    el("span", { class: "name", title: e.tasks.join("; ") }, e.tasks.join("; ") || "(no task)"),
    el("span", { class: "meta" }, `${e.length}`),
    e.success == null ? null : el("span", { class: e.success ? "ok" : "fail" }, e.success ? "✓" : "✗"))));
  if (d.episodes.length) await openEpisode(0);
  else $("#main").replaceChildren(el("p", { class: "muted" }, "This dataset has no episodes."));
}

async function openEpisode(pos) {
  if (!vip.source || vip.source.kind !== "dataset") return;
  pos = clamp(pos, 0, vip.episodes.length - 1);
  stopPlaying();
  const s = vip.source;
  const ep = await api(`api/sources/${s.id}/episodes/${pos}`);
  vip.episode = ep;
  vip.length = ep.length;
  vip.flowCache = new Map();
  vip.flowStride = null;
  mark($("#episodes"), "data-episode", pos);
  const item = $(`[data-episode="${pos}"]`);
  if (item) item.scrollIntoView({ block: "nearest" });
  const cams = ep.cameras.map((c) => {
    const canvas = el("canvas", { class: "camera", "data-camera": c.key, width: c.width * 2, height: c.height * 2 });
    return el("div", { class: "cam" }, canvas, el("span", { class: "label" }, c.name));
  });
  const panels = ep.panels.map((p) => panelElement(p.name, p.lines.map((l) => l.name), (x) => seek(x)));
  $("#main").replaceChildren(
    el("h2", {}, `Episode ${ep.index}`, " ", el("span", { class: "muted" }, `· ${ep.length} frames · ${ep.tasks.join("; ")}`),
      ep.success == null ? null : el("span", { class: ep.success ? "ok" : "fail" }, ep.success ? "  ✓ success" : "  ✗ not a success")),
    timeline(ep.length, ep.fps, [
      el("label", {}, el("input", { type: "checkbox", id: "flows", checked: vip.showFlows, disabled: !ep.flows, onchange: (e) => { vip.showFlows = e.target.checked; seek(vip.t); } }), ep.flows ? " flows (f)" : " no flows"),
      el("label", {}, el("input", { type: "checkbox", id: "boxes", checked: vip.showBoxes, disabled: !Object.keys(ep.boxes).length, onchange: (e) => { vip.showBoxes = e.target.checked; seek(vip.t); } }), " target box (b)"),
    ]),
    el("div", { class: "cams" }, cams),
    el("div", { class: "panels" }, panels));
  vip.panels = ep.panels.map((p, i) => ({ canvas: panels[i].querySelector("canvas"), xs: null, lines: p.lines.map((l) => l.values) }));
  vip.draw = drawDatasetFrame;
  vip.frameUrl = (cam, t) => `api/sources/${s.id}/episodes/${pos}/frames/${encodeURIComponent(cam)}/${t}?v=${vip.session}`;
  await seek(0);
}

async function flowsAt(t) {
  const ep = vip.episode;
  if (!ep.flows || !vip.showFlows) return null;
  // Frames of one clip share its flows: once the stride is known, one request per clip.
  const key = vip.flowStride ? Math.floor(t / vip.flowStride) * vip.flowStride : t;
  if (!vip.flowCache.has(key)) {
    const got = api(`api/sources/${vip.source.id}/episodes/${ep.position}/flows/${t}`);
    vip.flowCache.set(key, got);
    got.then((f) => { if (f) { vip.flowStride = f.clip_stride; vip.flowCache.set(f.start, got); } }).catch(() => { });
  }
  return vip.flowCache.get(key);
}

async function drawDatasetFrame(t, token) {
  const ep = vip.episode;
  const [imgs, flows] = await Promise.all([
    Promise.all(ep.cameras.map((c) => loadImage(vip.frameUrl(c.key, t)))),
    flowsAt(t).catch(() => null),
  ]);
  if (token !== vip.seekToken) return;
  ep.cameras.forEach((c, i) => {
    const canvas = $(`canvas[data-camera="${CSS.escape(c.key)}"]`);
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(imgs[i], 0, 0, canvas.width, canvas.height);
    if (flows && flows.cameras[c.key]) drawFlows(ctx, canvas, flows, flows.cameras[c.key], t);
    const boxes = ep.boxes[c.key];
    if (vip.showBoxes && boxes) {
      const stage = ep.stage ? ep.stage[t] : 0;
      const staged = ep.stage && ep.stage.some((x) => x > 0);
      drawBox(ctx, canvas, boxes[t], STAGE_COLORS[stage % STAGE_COLORS.length], staged ? `target · stage ${stage}` : "target");
    }
  });
  for (const p of vip.panels) drawPanel(p, t);
}

function drawBox(ctx, canvas, b, color, label) {
  if (!b || b[0] < 0) return;
  const [W, H] = [canvas.width, canvas.height];
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.strokeRect(b[0] * W, b[1] * H, (b[2] - b[0]) * W, (b[3] - b[1]) * H);
  ctx.fillStyle = color;
  ctx.font = "11px DejaVu Sans, sans-serif";
  ctx.fillText(label, b[0] * W + 2, Math.max(11, b[1] * H - 3));
}

function drawFlows(ctx, canvas, flows, clip, t) {
  const [W, H] = [canvas.width, canvas.height];
  const fr = flows.frames;
  // Where the current frame falls between the time samples.
  let s = fr.length - 1;
  for (let k = 0; k + 1 < fr.length; k++) if (t <= fr[k + 1]) { s = k + (t - fr[k]) / Math.max(1, fr[k + 1] - fr[k]); break; }
  ctx.lineWidth = 1.5;
  clip.tracks.forEach((track, i) => {
    const color = COLORS[i % COLORS.length];
    ctx.strokeStyle = color;
    ctx.globalAlpha = clip.usable ? 0.9 : 0.4;
    ctx.beginPath();
    track.forEach(([x, y], k) => { if (k === 0) ctx.moveTo(x * W, y * H); else ctx.lineTo(x * W, y * H); });
    ctx.stroke();
    const k = Math.min(Math.floor(s), track.length - 1);
    const f = s - k;
    const a = track[k], b = track[Math.min(k + 1, track.length - 1)];
    const x = (a[0] + (b[0] - a[0]) * f) * W, y = (a[1] + (b[1] - a[1]) * f) * H;
    ctx.fillStyle = color;
    ctx.beginPath();
    ctx.arc(x, y, 3, 0, Math.PI * 2);
    ctx.fill();
  });
  ctx.globalAlpha = 1;
}

// ---------------------------------------------------------------------------------------
// Timeline and playback (datasets and evaluation videos)

function timeline(length, fps, extra = []) {
  vip.fps = fps || 30;
  const slider = el("input", { type: "range", id: "slider", min: 0, max: Math.max(0, length - 1), value: 0, oninput: (e) => seek(+e.target.value) });
  return el("div", { class: "timeline" },
    el("button", { title: "First frame (Home)", onclick: () => seek(0) }, "«"),
    el("button", { title: "Previous frame (←)", onclick: () => seek(vip.t - 1) }, "‹"),
    el("button", { id: "play", title: "Play / pause (space)", onclick: togglePlay }, "▶"),
    el("button", { title: "Next frame (→)", onclick: () => seek(vip.t + 1) }, "›"),
    el("button", { title: "Last frame (End)", onclick: () => seek(vip.length - 1) }, "»"),
    slider,
    el("span", { class: "frame", id: "frame-label" }, ""),
    el("span", { class: "toggles" }, extra));
}

async function seek(t) {
  if (!vip.draw || !vip.length) return;
  t = clamp(Math.round(t), 0, vip.length - 1);
  vip.t = t;
  const slider = $("#slider");
  if (slider) slider.value = t;
  const label = $("#frame-label");
  if (label) label.textContent = `${t + 1} / ${vip.length} · ${(t / vip.fps).toFixed(2)} s`;
  const token = vip.seekToken = (vip.seekToken || 0) + 1;
  try {
    await vip.draw(t, token);
    if (token === vip.seekToken) { vip.shownT = t; vip.drawn += 1; }
  } catch (e) {
    toast(e.message);
    stopPlaying();
  }
}

function togglePlay() { if (vip.playing) stopPlaying(); else play(); }
function stopPlaying() { vip.playing = false; const b = $("#play"); if (b) b.textContent = "▶"; }
async function play() {
  if (!vip.draw) return;
  if (vip.t >= vip.length - 1) await seek(0);
  vip.playing = true;
  $("#play").textContent = "❚❚";
  while (vip.playing && vip.t < vip.length - 1) {
    const t0 = performance.now();
    await seek(vip.t + 1);
    await sleep(Math.max(0, 1000 / vip.fps - (performance.now() - t0)));
  }
  stopPlaying();
}

// ---------------------------------------------------------------------------------------
// Curves

function panelElement(name, lineNames, onSeek) {
  const canvas = el("canvas", { width: 840, height: 300 });
  const pick = (e) => {
    const r = canvas.getBoundingClientRect();
    const p = vip.panels && vip.panels.find((x) => x.canvas === canvas);
    if (!p || !p.frame) return;
    const { left, width, n } = p.frame;
    onSeek(((e.clientX - r.left) * canvas.width / r.width - left) / width * (n - 1));
  };
  canvas.addEventListener("mousedown", (e) => { pick(e); canvas.onmousemove = pick; });
  window.addEventListener("mouseup", () => { canvas.onmousemove = null; });
  const legend = lineNames.length > 1 || lineNames[0] !== name
    ? el("div", { class: "legend" }, lineNames.slice(0, 24).map((n, i) => el("span", {}, el("i", { style: `background:${COLORS[i % COLORS.length]}` }), n)))
    : null;
  return el("div", { class: "panel" }, el("div", { class: "title" }, name), canvas, legend);
}

// Draws a panel's lines (`p.lines`: arrays of y; `p.xs`: their x, or the index) with a cursor
// at `cursor` (an x value) when given.
function drawPanel(p, cursor, opts = {}) {
  const c = p.canvas, ctx = c.getContext("2d");
  const W = c.width, H = c.height, left = 64, right = 10, top = 10, bottom = 26;
  ctx.clearRect(0, 0, W, H);
  const n = Math.max(...p.lines.map((l) => l.length), 1);
  const xs = p.xs || null;
  let lo = Infinity, hi = -Infinity;
  for (const l of p.lines) for (const v of l) if (Number.isFinite(v)) { lo = Math.min(lo, opts.log ? Math.log10(Math.max(v, 1e-12)) : v); hi = Math.max(hi, opts.log ? Math.log10(Math.max(v, 1e-12)) : v); }
  if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const pad = (hi - lo) * 0.06; lo -= pad; hi += pad;
  const x0 = xs ? xs[0] : 0, x1 = xs ? xs[xs.length - 1] : n - 1;
  const X = (x) => left + (x - x0) / Math.max(1e-9, x1 - x0) * (W - left - right);
  const Y = (v) => top + (1 - ((opts.log ? Math.log10(Math.max(v, 1e-12)) : v) - lo) / (hi - lo)) * (H - top - bottom);
  p.frame = { left, width: W - left - right, n };
  ctx.strokeStyle = "#2e333d"; ctx.fillStyle = "#8b93a1"; ctx.font = "18px DejaVu Sans, sans-serif"; ctx.lineWidth = 1;
  for (let k = 0; k <= 3; k++) {
    const v = lo + (hi - lo) * k / 3, y = top + (1 - k / 3) * (H - top - bottom);
    ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(W - right, y); ctx.stroke();
    const shown = opts.log ? Math.pow(10, v) : v;
    ctx.fillText(Math.abs(shown) >= 1000 || (Math.abs(shown) < 0.01 && shown !== 0) ? shown.toExponential(1) : shown.toFixed(2), 2, y + 6);
  }
  ctx.fillText(String(x0), left, H - 4);
  const endLabel = String(x1);
  ctx.fillText(endLabel, W - right - ctx.measureText(endLabel).width, H - 4);
  ctx.lineWidth = 2.5;
  p.lines.forEach((l, i) => {
    ctx.strokeStyle = COLORS[i % COLORS.length];
    ctx.beginPath();
    let started = false;
    l.forEach((v, k) => {
      if (!Number.isFinite(v)) return;
      const x = X(xs ? xs[k] : k), y = Y(v);
      if (!started) { ctx.moveTo(x, y); started = true; } else ctx.lineTo(x, y);
    });
    ctx.stroke();
  });
  if (cursor != null) {
    ctx.strokeStyle = "#ffffff"; ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(X(cursor), top); ctx.lineTo(X(cursor), H - bottom); ctx.stroke();
  }
}

// ---------------------------------------------------------------------------------------
// Runs: curves re-read every two seconds while the run trains

async function openRun(s) {
  const draw = async () => {
    const m = await api(`api/sources/${s.id}/metrics`);
    if (vip.source !== s) return;
    const groups = new Map();
    for (const [name, pts] of Object.entries(m.fields)) {
      if (name === "step" || !pts.length) continue;
      const g = name.split(/[./]/)[0];
      if (!groups.has(g)) groups.set(g, []);
      groups.get(g).push([name, pts]);
    }
    if (!vip.runPanels || vip.runPanels.key !== [...groups.keys()].join()) {
      const panels = [...groups.entries()].map(([g, fields]) => panelElement(g, fields.map((f) => f[0]), () => { }));
      const run = m.run || {};
      const facts = Object.entries(run).filter(([, v]) => v == null || typeof v !== "object").slice(0, 24);
      $("#main").replaceChildren(
        el("h2", {}, "Training run ", el("span", { class: "muted" }, s.name)),
        el("p", { class: "muted", id: "run-status" }, ""),
        facts.length ? el("div", { class: "kv" }, facts.flatMap(([k, v]) => [el("div", {}, k), el("div", {}, String(v))])) : null,
        el("div", { class: "panels" }, panels));
      vip.runPanels = { key: [...groups.keys()].join(), canvases: panels.map((p) => p.querySelector("canvas")) };
    }
    [...groups.values()].forEach((fields, i) => {
      const steps = fields[0][1].map((p) => p[0]);
      const lines = fields.map(([, pts]) => { const at = new Map(pts); return steps.map((x) => at.has(x) ? at.get(x) : NaN); });
      const g = [...groups.keys()][i];
      drawPanel({ canvas: vip.runPanels.canvases[i], xs: steps, lines }, null, { log: g === "loss" && lines.flat().every((v) => !(v <= 0)) });
    });
    const loss = m.fields.loss;
    $("#run-status").textContent = loss && loss.length
      ? `step ${loss[loss.length - 1][0]} · loss ${loss[loss.length - 1][1].toPrecision(4)} · updated ${new Date().toLocaleTimeString()}`
      : "no step logged yet";
    vip.drawn += 1;
  };
  vip.runPanels = null;
  await draw();
  vip.poll = setInterval(() => draw().catch((e) => toast(e.message)), 2000);
}

// ---------------------------------------------------------------------------------------
// Evaluations: episodes with success / failure and their videos (the instruction box drawn in)

async function openEval(s) {
  const v = await api(`api/sources/${s.id}/eval`);
  const r = v.report;
  vip.evalView = v;
  const results = r.results || [];
  $("#episodes").replaceChildren(el("h3", {}, `${r.successes} / ${r.episodes} succeeded`),
    ...results.map((e, k) => el("div", { class: "item", "data-episode": k, onclick: () => openEvalEpisode(k) },
      el("span", { class: e.success ? "ok" : "fail" }, e.success ? "✓" : "✗"),
      el("span", { class: "name" }, `#${e.episode} seed ${e.seed}`),
      el("span", { class: "meta" }, `reward ${e.reward} · ${e.length} steps${v.videos[k] ? " · video" : ""}`))));
  const ci = r.success_ci95 || [0, 0];
  $("#main").replaceChildren(
    el("h2", {}, `Evaluation: ${r.task} `, el("span", { class: "muted" }, `· ${r.policy} · ${r.instruction}`)),
    el("div", { class: "kv" },
      el("div", {}, "success rate"), el("div", {}, `${(r.success_rate * 100).toFixed(1)} % (${r.successes}/${r.episodes}; 95 % CI ${(ci[0] * 100).toFixed(0)}–${(ci[1] * 100).toFixed(0)} %)`),
      el("div", {}, "mean reward"), el("div", {}, (r.mean_reward ?? 0).toFixed(3)),
      el("div", {}, "reached"), el("div", {}, JSON.stringify(r.reached)),
      el("div", {}, "perturbation"), el("div", {}, JSON.stringify(r.perturbation)),
      el("div", {}, "stage source"), el("div", {}, String(r.stage_source)),
      el("div", {}, "mean length"), el("div", {}, `${(r.mean_length ?? 0).toFixed(0)} steps`)),
    el("div", { id: "eval-episode" }, el("p", { class: "muted" }, Object.keys(v.videos).length ? "Pick an episode with a video." : "No video was recorded (vip eval --video-every N).")));
  const firstVideo = Object.keys(v.videos)[0];
  if (firstVideo != null) await openEvalEpisode(+firstVideo);
}

async function openEvalEpisode(k) {
  stopPlaying();
  const s = vip.source, v = vip.evalView, e = v.report.results[k];
  mark($("#episodes"), "data-episode", k);
  const box = $("#eval-episode");
  if (!v.videos[k]) {
    box.replaceChildren(el("p", { class: "muted" }, `Episode ${e.episode} has no video.`));
    vip.draw = null;
    return;
  }
  const canvas = el("canvas", { class: "camera", width: 10, height: 10, style: "width:100%" });
  box.replaceChildren(
    el("h2", {}, `Episode ${e.episode} `, el("span", { class: e.success ? "ok" : "fail" }, e.success ? "✓ success" : "✗ failure"), el("span", { class: "muted" }, ` · seed ${e.seed} · reward ${e.reward} · ${v.videos[k]}`)),
    timeline(e.length, 30),
    el("div", { class: "cam", style: "margin-top:10px" }, canvas));
  vip.length = Math.max(1, e.length);
  vip.draw = async (t, token) => {
    const img = await loadImage(`api/sources/${s.id}/eval/${k}/frames/${t}?v=${vip.session}`);
    if (token !== vip.seekToken) return;
    if (canvas.width !== img.width) { canvas.width = img.width; canvas.height = img.height; }
    canvas.getContext("2d").drawImage(img, 0, 0);
  };
  await seek(0);
}

// ---------------------------------------------------------------------------------------
// Experiments: the report, its tables and charts

async function openExperiment(s) {
  const html = await api(`api/sources/${s.id}/report`);
  const div = el("div", { class: "report" });
  div.innerHTML = html;
  $("#main").replaceChildren(div);
  vip.drawn += 1;
}

// ---------------------------------------------------------------------------------------
// Keyboard

const VIEW_KEYS = [["Space", "play / pause"], ["← →", "previous / next frame (Shift: 10)"], ["Home End", "first / last frame"],
  ["↑ ↓", "previous / next episode"], ["f", "point flows on / off"], ["b", "target box on / off"], ["?", "this help"]];
const TELEOP_KEYS = [["W S", "forward / back (x)"], ["A D", "left / right (y)"], ["R F", "up / down (z)"], ["Q E", "turn the hand (yaw)"],
  ["Shift", "held: a quarter of the speed, to line up a grasp"], ["Space", "close / open the gripper"], ["Enter", "start; save a successful episode"], ["Backspace", "discard the episode"],
  ["Gamepad", "left stick x/y, right stick z/yaw, A gripper, Start start/save, B discard"]];

function setHelp(keys) {
  $("#help").replaceChildren(el("div", { class: "keys" }, keys.map(([k, what]) => el("div", {}, ...k.split(" ").map((x) => [el("kbd", {}, x), " "]), what))));
}

function onKey(e) {
  if (e.target instanceof HTMLInputElement && e.target.type !== "range" && e.target.type !== "checkbox") return;
  if (e.key === "?") { $("#help").hidden = !$("#help").hidden; return; }
  if (vip.mode === "teleop") { teleopKey(e, true); return; }
  const step = e.shiftKey ? 10 : 1;
  switch (e.key) {
    case " ": togglePlay(); break;
    case "ArrowRight": stopPlaying(); seek(vip.t + step); break;
    case "ArrowLeft": stopPlaying(); seek(vip.t - step); break;
    case "Home": seek(0); break;
    case "End": seek(vip.length - 1); break;
    case "ArrowDown": if (vip.episode) openEpisode(vip.episode.position + 1); else return; break;
    case "ArrowUp": if (vip.episode) openEpisode(vip.episode.position - 1); else return; break;
    case "f": { const c = $("#flows"); if (c && !c.disabled) { c.checked = !c.checked; vip.showFlows = c.checked; seek(vip.t); } break; }
    case "b": { const c = $("#boxes"); if (c && !c.disabled) { c.checked = !c.checked; vip.showBoxes = c.checked; seek(vip.t); } break; }
    default: return;
  }
  e.preventDefault();
}
function onKeyUp(e) { if (vip.mode === "teleop") teleopKey(e, false); }

// ---------------------------------------------------------------------------------------
// Teleoperation

// Shift held: this fraction of the speed (keys and gamepad alike).
const SLOW = 0.25;
const MOTION_KEYS = { w: [0, 1], s: [0, -1], a: [1, 1], d: [1, -1], r: [2, 1], f: [2, -1], q: [3, 1], e: [3, -1] };

function startTeleop(status) {
  const T = vip.teleop = { held: new Set(), slow: false, close: false, status, lastFrame: 0, frames: 0, latencies: [], pending: null, sent: null, pad: null };
  setHelp(TELEOP_KEYS);
  const canvas = el("canvas", { id: "teleop-view", width: 640, height: 480 });
  $("#main").replaceChildren(el("div", { class: "teleop" },
    el("div", { class: "view" }, canvas, el("div", { class: "muted", id: "teleop-cams" }, "front · left / right · hand")),
    el("div", { class: "side" },
      el("h2", {}, "Teleoperation ", el("span", { class: "phase", id: "phase" }, "")),
      el("p", { id: "instruction" }, ""),
      el("div", { class: "kv", id: "teleop-facts" }),
      el("div", { class: "bar" }, el("div", { id: "time-bar", style: "width:0" })),
      el("div", { class: "buttons" },
        el("button", { class: "primary", id: "start", onclick: () => press("start") }, "Start"),
        el("button", { id: "save", onclick: () => press("save") }, "Save"),
        el("button", { class: "danger", id: "discard", onclick: () => press("discard") }, "Discard"),
        el("button", { id: "finish", onclick: () => { if (confirm("Write the saved episodes and end the session?")) press("finish"); } }, "Finish")),
      el("p", { id: "message", class: "muted" }, ""),
      el("div", { class: "keys" }, TELEOP_KEYS.map(([k, what]) => el("div", {}, ...k.split(" ").map((x) => [el("kbd", {}, x), " "]), what))),
      el("p", { id: "gamepad", class: "muted" }, "No gamepad (press a button on it to connect)."))));
  showStatus(status);
  frameLoop();
  setInterval(() => api("api/teleop/state").then(showStatus).catch(() => { }), 250);
  // The server stops the arm when commands stop coming: held keys are re-sent.
  setInterval(() => { if (T.held.size || T.padActive) sendCommand(true); }, 200);
  requestAnimationFrame(pollGamepad);
  // Keys held when the page loses focus never see their key-up: let go of them all.
  const release = () => {
    if (!T.held.size && !T.slow) return;
    T.held.clear(); T.slow = false; sendCommand(false);
  };
  window.addEventListener("blur", release);
  document.addEventListener("visibilitychange", () => { if (document.hidden) release(); });
}

function showStatus(s) {
  const T = vip.teleop;
  if (!s) return;
  T.status = s;
  // Outside an episode the session's gripper is the truth (a new layout opens it).
  if (s.phase !== "running") T.close = s.close;
  $("#phase").textContent = s.phase;
  $("#phase").className = `phase ${s.phase}`;
  $("#instruction").textContent = s.instruction;
  $("#teleop-facts").replaceChildren(...[
    ["task", s.task], ["seed", s.seed], ["step", `${s.step} / ${s.max_steps}`],
    ["reward", `${s.reward} / ${s.max_reward}${s.success ? " ✓" : ""}`], ["stage", s.stage],
    ["gripper", T.close ? "closed" : "open"], ["saved", `${s.saved} episodes · ${s.saved_frames} frames`],
    ["discarded", s.discarded], ["step time", `${s.step_ms.toFixed(1)} ms (${s.control_hz} Hz)`], ["writes to", s.out],
  ].flatMap(([k, v]) => [el("div", {}, k), el("div", {}, String(v))]));
  $("#time-bar").style.width = `${(100 * s.step / Math.max(1, s.max_steps)).toFixed(1)}%`;
  $("#message").textContent = s.message;
  $("#start").disabled = s.phase !== "ready";
  $("#save").disabled = !(s.phase === "ended" && s.success);
  $("#discard").disabled = !(s.phase === "running" || s.phase === "ended");
  $("#finish").disabled = s.phase === "finished";
}

async function frameLoop() {
  const T = vip.teleop;
  const canvas = $("#teleop-view");
  while (T.status.phase !== "finished") {
    let r;
    try { r = await fetch(`api/teleop/frame?after=${T.lastFrame}`); } catch (_) { await sleep(500); continue; }
    if (r.status === 204) continue;
    if (!r.ok) { await sleep(500); continue; }
    const id = +r.headers.get("x-frame");
    const bmp = await createImageBitmap(await r.blob());
    if (canvas.width !== bmp.width * 2) { canvas.width = bmp.width * 2; canvas.height = bmp.height * 2; }
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(bmp, 0, 0, canvas.width, canvas.height);
    T.lastFrame = id;
    T.frames += 1;
    // Key-to-frame latency: from the key press to the first frame made after the server took
    // the command.
    if (T.pending && T.pending.after != null && id > T.pending.after) {
      T.latencies.push(performance.now() - T.pending.t0);
      T.pending = null;
    }
  }
}

function commandNow() {
  const T = vip.teleop;
  const axes = [0, 0, 0, 0];
  for (const k of T.held) { const [i, v] = MOTION_KEYS[k]; axes[i] += v; }
  if (T.pad) for (let i = 0; i < 4; i++) if (Math.abs(T.pad[i]) > Math.abs(axes[i])) axes[i] = T.pad[i];
  const scale = T.slow ? SLOW : 1;
  return { move: axes.slice(0, 3).map((v) => clamp(v, -1, 1) * scale), yaw: clamp(axes[3], -1, 1) * scale, close: T.close };
}

async function sendCommand(refresh = false, t0 = null) {
  const T = vip.teleop;
  const c = commandNow();
  const key = JSON.stringify(c);
  if (refresh === false && key === T.sent) return;
  T.sent = key;
  const pending = t0 != null ? (T.pending = { t0, after: null }) : null;
  try {
    const s = await api("api/teleop/command", { method: "POST", headers: { "content-type": "application/json" }, body: key });
    if (pending) pending.after = s.frame;
  } catch (e) { toast(e.message); }
}

// Enter / Start: save an episode that ended, else start one. Decided on the session's state
// now, not the last polled one (an episode may have ended since).
async function startOrSave() {
  try {
    const s = await api("api/teleop/state");
    showStatus(s);
    await press(s.phase === "ended" ? "save" : "start");
  } catch (e) { toast(e.message); }
}

async function press(button) {
  try {
    const s = await api(`api/teleop/${button}`, { method: "POST" });
    showStatus(s);
    if (button === "finish") toast(s.message, "info");
  } catch (e) { toast(e.message); }
}

function teleopKey(e, down) {
  const T = vip.teleop;
  const k = e.key.length === 1 ? e.key.toLowerCase() : e.key;
  if (k === "Shift") {
    if (T.slow !== down) { T.slow = down; sendCommand(false, performance.now()); }
    return;
  } else if (MOTION_KEYS[k]) {
    if (down) { if (T.held.has(k)) { e.preventDefault(); return; } T.held.add(k); } else T.held.delete(k);
    sendCommand(false, performance.now());
  } else if (k === " " && down && !e.repeat) {
    T.close = !T.close;
    sendCommand(false, performance.now());
  } else if (k === "Enter" && down && !e.repeat) {
    startOrSave();
  } else if (k === "Backspace" && down && !e.repeat) {
    press("discard");
  } else return;
  e.preventDefault();
}

// Gamepad: left stick moves in the table plane, right stick lifts and turns, A toggles the
// gripper, Start starts (or saves), B discards. Read every animation frame.
function pollGamepad() {
  const T = vip.teleop;
  const pad = [...(navigator.getGamepads ? navigator.getGamepads() : [])].find((p) => p && p.connected);
  if (pad) {
    const dz = (v) => (Math.abs(v) < 0.15 ? 0 : v);
    const a = pad.axes;
    T.pad = [-dz(a[1] || 0), -dz(a[0] || 0), -dz(a[3] || 0), -dz(a[2] || 0)];
    T.padActive = T.pad.some((v) => v !== 0);
    const pressed = (i) => pad.buttons[i] && pad.buttons[i].pressed;
    const was = T.padButtons || [];
    const edge = (i) => pressed(i) && !was[i];
    if (edge(0)) T.close = !T.close;
    if (edge(9)) startOrSave();
    if (edge(1)) press("discard");
    T.padButtons = pad.buttons.map((b) => b.pressed);
    $("#gamepad").textContent = `Gamepad: ${pad.id}`;
    sendCommand(false);
  } else if (T.pad) {
    T.pad = null; T.padActive = false;
    $("#gamepad").textContent = "Gamepad disconnected.";
    sendCommand(false);
  }
  if (T.status.phase !== "finished") requestAnimationFrame(pollGamepad);
}

start().catch((e) => { $("#main").replaceChildren(el("p", { class: "fail" }, e.message)); toast(e.message); });
