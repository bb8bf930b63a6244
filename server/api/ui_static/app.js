// The job page of isomarch (server/api/ui.py): plain JavaScript, no build, no library.
// It speaks only the public HTTP API, with the tab's token (sessionStorage) as a bearer
// header when the service has one; the event stream is read with fetch() for that reason
// (an EventSource cannot send a header).
"use strict";

const TOKEN_KEY = "isomarch.token";
const LIST_EVERY_MS = 3000;      // jobs list refresh
const JOB_EVERY_MS = 5000;       // selected job refresh, besides the one after each event
const THUMBS_AT_ONCE = 4;        // thumbnail requests in flight
const TERMINAL = new Set(["done", "failed", "canceled"]);

const $ = (id) => document.getElementById(id);
const api = (path) => new URL(path, document.baseURI).toString();

const state = {
  token: sessionStorage.getItem(TOKEN_KEY) || "",
  jobs: [],
  selected: null,       // job id
  job: null,            // the selected job resource
  follow: null,         // AbortController of the selected job's event stream
  lastEvent: new Map(), // job id -> last event id seen (resume after a retry)
  tiles: [],            // frame -> its tile in the grid (selected job)
  thumbs: new Map(),    // frame -> object URL of its thumbnail (selected job)
  thumbQueue: [],
  thumbsLoading: 0,
  streaming: null,      // the AbortController of the event stream that is open, if one is
};

// -- HTTP
class Unauthorized extends Error {}

function headers(extra = {}) {
  const h = { ...extra };
  if (state.token) h.Authorization = `Bearer ${state.token}`;
  return h;
}

async function request(path, { method = "GET", accept = "application/json", signal } = {}) {
  const res = await fetch(api(path), { method, signal, headers: headers({ Accept: accept }) });
  if (res.status === 401) {
    needToken();
    throw new Unauthorized();
  }
  setConn("ok");
  return res;
}

async function json(path, opts) {
  const res = await request(path, opts);
  const body = await res.json().catch(() => null);
  if (!res.ok) throw new Error((body && body.message) || `${res.status} ${res.statusText}`);
  return body;
}

// -- banner, connection dot, token
function banner(text, kind = "error") {
  const b = $("banner");
  b.textContent = text || "";
  b.dataset.kind = kind;
  b.hidden = !text;
}

function setConn(s) {
  if (s === "ok" && state.streaming) s = "live";  // green with a halo while a stream is open
  $("conn").dataset.state = s;
  if (s === "ok" && $("banner").dataset.kind !== "info") banner("");
}

function needToken() {
  setConn("auth");
  banner(state.token
    ? "The service refused this token. Enter the right one above."
    : "This service needs a token: enter it above (it is kept for this tab only).");
  $("token").focus();
}

function useToken(value) {
  state.token = value.trim();
  if (state.token) sessionStorage.setItem(TOKEN_KEY, state.token);
  else sessionStorage.removeItem(TOKEN_KEY);
  $("token").value = state.token;
  banner("");
  refreshList();
  if (state.selected) select(state.selected, true);
}

// -- formatting
function duration(s) {
  if (s == null || !isFinite(s)) return "–";
  if (s < 1) return `${Math.round(s * 1000)} ms`;
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m} min ${Math.round(s - 60 * m)} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

const pct = (p) => `${Math.floor(100 * p)}%`;
const two = (n) => String(n).padStart(2, "0");

function when(t) {  // local time: 14:05:09 today, else 2026-01-31 14:05
  if (t == null) return "–";
  const d = new Date(t * 1000);
  const time = `${two(d.getHours())}:${two(d.getMinutes())}`;
  if (d.toDateString() === new Date().toDateString()) return `${time}:${two(d.getSeconds())}`;
  return `${d.getFullYear()}-${two(d.getMonth() + 1)}-${two(d.getDate())} ${time}`;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else e[k] = v;
  }
  e.append(...children);
  return e;
}

function pill(s, extra = "") {
  return el("span", { class: `pill ${extra}`.trim(), "data-state": s }, s);
}

// -- the jobs list
async function refreshList() {
  const filter = $("state-filter").value;
  const q = new URLSearchParams({ limit: "100" });
  if (filter) q.set("state", filter);
  try {
    const list = await json(`v1/jobs?${q}`);
    state.jobs = list.jobs;
    renderList();
  } catch (e) {
    if (!(e instanceof Unauthorized)) failed(e);
  }
}

function failed(e) {
  setConn("down");
  banner(`Cannot reach the service: ${e.message}`);
}

function renderList() {
  // one <li> per job, kept from one refresh to the next (focus, hover and clicks survive)
  const ul = $("jobs");
  const old = new Map([...ul.children].map((li) => [li.dataset.jobId, li]));
  const items = state.jobs.map((j) => {
    let li = old.get(j.id);
    if (!li) {
      li = el("li", { class: "job", "data-job-id": j.id, tabIndex: 0 });
      li.addEventListener("click", () => { location.hash = `#/jobs/${j.id}`; });
      li.addEventListener("keydown", (ev) => { if (ev.key === "Enter") li.click(); });
    }
    const bar = el("div", { class: "bar" });
    bar.style.width = pct(j.progress);
    const left = j.state === "running" && j.eta_s != null ? ` · ${duration(j.eta_s)} left` : "";
    li.dataset.state = j.state;
    li.classList.toggle("selected", j.id === state.selected);
    li.replaceChildren(
      el("div", { class: "job-line" },
        el("span", { class: "job-name" }, j.name || "untitled"), pill(j.state)),
      el("div", { class: "job-line sub" },
        el("code", {}, j.id.slice(0, 8)),
        el("span", {}, `${j.counts.done}/${j.frame_count} frames${left}`)),
      el("div", { class: "progress" }, bar));
    return li;
  });
  ul.replaceChildren(...items);
  $("jobs-empty").hidden = items.length > 0;
}

// -- the selected job
function clearThumbs() {
  for (const url of state.thumbs.values()) URL.revokeObjectURL(url);
  state.thumbs.clear();
  state.thumbQueue = [];
  state.tiles = [];
  visible.disconnect();
}

// A thumbnail is asked for only once its tile is on screen (or nearly): a job of thousands of
// frames costs the requests of the tiles one looks at, not one per frame.
const visible = new IntersectionObserver((entries) => {
  for (const e of entries) {
    const t = e.target;
    t.dataset.visible = e.isIntersecting ? "1" : "";
    if (e.isIntersecting) wantThumb(Number(t.dataset.frame));
  }
}, { rootMargin: "300px 0px" });

async function select(id, force = false) {
  if (state.selected === id && !force) return;
  if (state.follow) state.follow.abort();
  state.follow = null;
  if (state.selected !== id) {
    clearThumbs();
    $("grid").replaceChildren();
  }
  state.selected = id;
  state.job = null;
  renderList();
  $("placeholder").hidden = !!id;
  $("detail").hidden = !id;
  if (!id) return;
  await refreshJob();
  follow(id);
}

let refreshTimer = null;
function refreshSoon() {  // one GET of the job per 250 ms at most (1.5 s for a big job)
  if (refreshTimer) return;
  const big = state.job && state.job.frame_count > 1000;
  refreshTimer = setTimeout(() => { refreshTimer = null; refreshJob(); }, big ? 1500 : 250);
}

async function refreshJob() {
  const id = state.selected;
  if (!id) return;
  try {
    const job = await json(`v1/jobs/${encodeURIComponent(id)}`);
    if (state.selected !== id) return;
    state.job = job;
    renderJob();
    // the list shows the same job: keep its line in step without waiting for the next poll
    const i = state.jobs.findIndex((j) => j.id === id);
    if (i >= 0) { state.jobs[i] = job; renderList(); }
  } catch (e) {
    if (e instanceof Unauthorized) return;
    banner(`Job ${id}: ${e.message}`);
  }
}

function renderJob() {
  const j = state.job;
  $("job-name").textContent = j.name || "untitled";
  const st = $("job-state");
  st.textContent = j.cancel_requested && !TERMINAL.has(j.state) ? "canceling" : j.state;
  st.dataset.state = j.state;
  $("job-id").textContent = j.id;
  $("job-bar").style.width = pct(j.progress);
  $("job-bar").dataset.state = j.state;
  const c = j.counts;
  $("stat-progress").textContent = pct(j.progress);
  $("stat-frames").textContent = `${c.done} / ${j.frame_count}`;
  // frames by state, each with the colour of its tiles (done always, the others when some are)
  $("legend").replaceChildren(...["done", "running", "queued", "failed", "canceled"]
    .filter((s) => s === "done" || c[s] > 0)
    .map((s) => el("span", { "data-state": s }, `${c[s]} ${s}`)));
  $("stat-elapsed").textContent = duration(j.timings.elapsed_s);
  $("stat-eta").textContent = TERMINAL.has(j.state) ? "–" : j.eta_s == null ? "estimating…"
    : duration(j.eta_s);
  $("stat-created").textContent = when(j.timings.created_at);
  $("stat-created").title = new Date(j.timings.created_at * 1000).toString();
  $("stat-priority").textContent = String(j.priority);
  // render.method "auto": what the job's frames run, the cost model's reason on hover
  $("stat-method").textContent = j.method_reason ? `auto: ${j.method_reason.split(":")[0]}`
    : "as set";
  $("stat-method").title = j.method_reason || "the method each frame's scene sets";
  $("cancel").disabled = TERMINAL.has(j.state) || j.cancel_requested;
  $("retry").disabled = c.failed + c.canceled === 0;
  renderGrid(j);
}

function renderGrid(j) {
  if (state.tiles.length !== j.frames.length) {
    visible.disconnect();
    state.tiles = j.frames.map((f) => tile(f.frame));
    $("grid").replaceChildren(...state.tiles);
    for (const t of state.tiles) visible.observe(t);
  }
  for (const f of j.frames) updateTile(f.frame, f.state, f);
}

function tile(k) {
  const t = el("figure", { class: "tile", "data-frame": String(k), "data-state": "queued" },
    el("div", { class: "thumb" }, el("span", { class: "thumb-state" }, "queued")),
    el("figcaption", {}, el("span", { class: "frame-no" }, `#${String(k).padStart(4, "0")}`),
      el("span", { class: "frame-info" }, "")));
  t.addEventListener("click", () => openViewer(k));
  return t;
}

function updateTile(k, s, f = null) {
  const t = state.tiles[k];
  if (!t) return;
  if (t.dataset.state === "done" && s !== "done" && state.thumbs.has(k)) {
    URL.revokeObjectURL(state.thumbs.get(k));  // rendered again (a retry): a new picture
    state.thumbs.delete(k);
    t.querySelector("img")?.remove();
  }
  t.dataset.state = s;
  t.querySelector(".thumb-state").textContent = s;
  const info = t.querySelector(".frame-info");
  if (f) {
    info.textContent = s === "done" ? duration(f.render_s ?? f.total_s)
      : s === "failed" ? "failed" : f.attempts > 1 ? `try ${f.attempts}` : "";
    t.title = f.error || "";
  }
  if (s === "done") wantThumb(k);
}

function wantThumb(k) {
  const t = state.tiles[k];
  if (!t || t.dataset.state !== "done" || !t.dataset.visible) return;
  if (state.thumbs.has(k) || state.thumbQueue.includes(k)) return;
  state.thumbQueue.push(k);
  pumpThumbs();
}

function thumbSize() {
  // the tiles' width in device pixels, rounded up to a multiple of 64 (one size, and so one
  // ETag, for every tile of a grid): a thumbnail shown about 1:1
  const tile = state.tiles.length ? state.tiles[0].querySelector(".thumb") : null;
  const css = tile ? tile.clientWidth : 200;
  const px = Math.ceil((css * (window.devicePixelRatio || 1)) / 64) * 64;
  return Math.max(64, Math.min(1024, px));
}

function pumpThumbs() {
  while (state.thumbsLoading < THUMBS_AT_ONCE && state.thumbQueue.length) {
    const k = state.thumbQueue.shift();
    if (!state.tiles[k]?.dataset.visible) continue;  // scrolled away meanwhile
    state.thumbsLoading++;
    loadThumb(state.selected, k).finally(() => { state.thumbsLoading--; pumpThumbs(); });
  }
}

async function loadThumb(id, k) {
  try {
    const res = await request(`v1/jobs/${encodeURIComponent(id)}/frames/${k}?size=${thumbSize()}`,
      { accept: "image/png" });
    if (!res.ok) return;
    const url = URL.createObjectURL(await res.blob());
    if (state.selected !== id || state.thumbs.has(k)) { URL.revokeObjectURL(url); return; }
    state.thumbs.set(k, url);
    const t = state.tiles[k].querySelector(".thumb");
    const img = el("img", { alt: `frame ${k}`, decoding: "async" });
    img.addEventListener("load", () => {
      // a frame much smaller than its tile is shown with square pixels rather than blurred
      img.classList.toggle("upscaled", 2 * img.naturalWidth <= img.clientWidth);
    });
    img.src = url;
    t.prepend(img);
  } catch (e) {
    if (!(e instanceof Unauthorized)) console.warn("thumbnail", k, e);
  }
}

// -- the event stream (Server-Sent Events over fetch, resumed with Last-Event-ID)
const FRAME_STATES = {
  "frame.queued": "queued", "frame.started": "running", "frame.done": "done",
  "frame.failed": "failed", "frame.canceled": "canceled",
};

function onEvent(id, type, ev) {
  if (type in FRAME_STATES && typeof ev.frame === "number") updateTile(ev.frame, FRAME_STATES[type]);
  refreshSoon();
}

async function follow(id) {
  const ctl = new AbortController();
  state.follow = ctl;
  let pause = 500;
  while (!ctl.signal.aborted) {
    try {
      const h = headers({ Accept: "text/event-stream" });
      const last = state.lastEvent.get(id);
      if (last) h["Last-Event-ID"] = String(last);
      const res = await fetch(api(`v1/jobs/${encodeURIComponent(id)}/events`),
        { headers: h, signal: ctl.signal, cache: "no-store" });
      if (res.status === 401) { needToken(); return; }
      if (!res.ok) return;  // deleted
      state.streaming = ctl;
      setConn("live");
      pause = 500;
      try {
        await readEvents(res.body, (evId, type, data) => {
          if (evId) state.lastEvent.set(id, Number(evId));
          let ev = {};
          try { ev = JSON.parse(data); } catch { /* a comment or an empty event */ }
          if (state.selected === id) onEvent(evId, type, ev);
        });
      } finally {
        if (state.streaming === ctl) state.streaming = null;
      }
    } catch (e) {
      if (ctl.signal.aborted) return;
    }
    if (ctl.signal.aborted) return;
    setConn("ok");
    // the stream ends after the job's terminal event; otherwise the connection dropped
    await refreshJob();
    if (state.job && state.job.id === id && TERMINAL.has(state.job.state)) return;
    await new Promise((r) => setTimeout(r, pause));
    pause = Math.min(10000, pause * 2);
  }
}

async function readEvents(body, dispatch) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  let id = "", type = "", data = [];
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buf += value;
    for (;;) {
      const m = /\r\n|\n|\r/.exec(buf);
      if (!m || (m[0] === "\r" && m.index === buf.length - 1)) break;  // a \r\n cut in two
      const line = buf.slice(0, m.index);
      buf = buf.slice(m.index + m[0].length);
      if (line === "") {
        if (data.length) dispatch(id, type || "message", data.join("\n"));
        type = ""; data = [];
        continue;
      }
      if (line.startsWith(":")) continue;
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? "" : line.slice(colon + 1);
      if (value.startsWith(" ")) value = value.slice(1);
      if (field === "id") id = value;
      else if (field === "event") type = value;
      else if (field === "data") data.push(value);
    }
  }
}

// -- actions
async function act(verb) {
  const id = state.selected;
  const btn = $(verb);
  btn.disabled = true;
  try {
    const res = await request(`v1/jobs/${encodeURIComponent(id)}/${verb}`, { method: "POST" });
    const body = await res.json().catch(() => null);
    if (!res.ok) throw new Error((body && body.message) || `${res.status}`);
    if (state.selected !== id) return;
    state.job = body;
    renderJob();
    if (verb === "retry") {  // the last stream ended with the job: follow it again
      if (state.follow) state.follow.abort();
      follow(id);  // from the last event seen (Last-Event-ID)
    }
    refreshList();
  } catch (e) {
    if (!(e instanceof Unauthorized)) banner(`${verb}: ${e.message}`);
    if (state.job) renderJob();
  }
}

// -- the frame viewer
let viewing = null;
async function openViewer(k) {
  const j = state.job;
  if (!j || j.frames[k]?.state !== "done") return;
  viewing = k;
  $("viewer-caption").textContent = `${j.name || "untitled"} · frame ${k}`;
  $("viewer-img").removeAttribute("src");
  $("viewer").hidden = false;
  const res = await request(`v1/jobs/${encodeURIComponent(j.id)}/frames/${k}?size=1600`,
    { accept: "image/png" });
  if (res.ok && viewing === k) $("viewer-img").src = URL.createObjectURL(await res.blob());
}

function closeViewer() {
  const img = $("viewer-img");
  if (img.src) URL.revokeObjectURL(img.src);
  img.removeAttribute("src");
  $("viewer").hidden = true;
  viewing = null;
}

async function downloadExr() {
  const j = state.job;
  const k = viewing;
  const res = await request(`v1/jobs/${encodeURIComponent(j.id)}/frames/${k}`,
    { accept: "image/x-exr" });
  if (!res.ok) return;
  const a = el("a", { href: URL.createObjectURL(await res.blob()),
    download: `frame_${String(k).padStart(6, "0")}.exr` });
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}

// -- wiring
function route() {
  const m = /^#\/jobs\/([A-Za-z0-9_-]{1,64})$/.exec(location.hash);
  select(m ? m[1] : null);
}

function start() {
  $("token").value = state.token;
  $("token-form").addEventListener("submit", (ev) => { ev.preventDefault(); useToken($("token").value); });
  $("token-clear").addEventListener("click", () => useToken(""));
  $("state-filter").addEventListener("change", refreshList);
  $("cancel").addEventListener("click", () => act("cancel"));
  $("retry").addEventListener("click", () => act("retry"));
  $("viewer-close").addEventListener("click", closeViewer);
  $("viewer-exr").addEventListener("click", downloadExr);
  $("viewer").addEventListener("click", (ev) => { if (ev.target === $("viewer")) closeViewer(); });
  document.addEventListener("keydown", (ev) => { if (ev.key === "Escape") closeViewer(); });
  window.addEventListener("hashchange", route);
  setInterval(() => { if (!document.hidden) refreshList(); }, LIST_EVERY_MS);
  setInterval(() => {
    if (!document.hidden && state.job && !TERMINAL.has(state.job.state)) refreshJob();
  }, JOB_EVERY_MS);
  refreshList();
  route();
}

start();
