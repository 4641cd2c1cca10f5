// The fnc feedback console page: live view (Server-Sent Events from /api/live) and ratings
// (POST /api/rate). No build step, no libraries. Ratings are kept in an outbox (also in
// localStorage, so a reload keeps them) and sent one at a time, in order, each with its
// own client id: a rating whose answer was lost is sent again with the same id, and the
// console takes an id only once.
"use strict";

const $ = (id) => document.getElementById(id);
const OUTBOX_KEY = "fnc-web-outbox";
const STEPS_SHOWN = 12;

const ui = {
  name: null,          // the instance shown
  source: null,        // its EventSource
  state: null,         // the last state pushed
  pinned: null,        // a step clicked to rate (else: the newest)
  taken: new Map(),    // id -> the console's answer, until the state lists it
  outbox: loadOutbox(),
  sending: false,
  channelsFor: null,   // the instance whose channels fill the select
  liveOk: false,
};

function loadOutbox() {
  try {
    const saved = JSON.parse(localStorage.getItem(OUTBOX_KEY) || "[]");
    return Array.isArray(saved) ? saved : [];
  } catch (e) {
    return [];
  }
}

function saveOutbox() {
  try { localStorage.setItem(OUTBOX_KEY, JSON.stringify(ui.outbox)); } catch (e) { /* full */ }
}

function newId() {
  if (window.crypto && crypto.randomUUID) return crypto.randomUUID();
  const bytes = new Uint8Array(16);
  crypto.getRandomValues(bytes);
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

function fmt(v) {
  if (v === null || v === undefined) return "–";
  if (Number.isInteger(v)) return String(v);
  return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(2)
    : String(Number(v.toPrecision(3)));
}

function fmtValue(v) { return v > 0 ? "+" + fmt(v) : fmt(v); }

function clock(t) { return t ? new Date(t * 1000).toLocaleTimeString() : ""; }

// ------------------------------------------------------------------ instances
async function refreshInstances() {
  try {
    const r = await fetch("/api/instances");
    const data = await r.json();
    const sel = $("instance");
    const names = new Set(data.instances || []);
    if (ui.name) names.add(ui.name);
    const have = Array.from(sel.options).map((o) => o.value).filter((v) => v);
    const want = Array.from(names).sort();
    if (have.join("\n") !== want.join("\n")) {
      sel.replaceChildren(el("option", { value: "" }, "(choose)"),
        ...want.map((n) => el("option", { value: n }, n)));
      sel.value = ui.name || "";
    }
    if (!ui.name && want.length === 1) choose(want[0]);
  } catch (e) { /* the console is down: the live stream says so */ }
}

function choose(name) {
  if (name === ui.name) return;
  if (ui.source) ui.source.close();
  ui.name = name || null;
  ui.state = null;
  ui.pinned = null;
  $("instance").value = name || "";
  const url = new URL(window.location);
  if (name) url.searchParams.set("name", name); else url.searchParams.delete("name");
  history.replaceState(null, "", url);
  if (name) connect(name);
  render();
}

// ------------------------------------------------------------------ live stream
function connect(name) {
  const es = new EventSource("/api/live?name=" + encodeURIComponent(name));
  ui.source = es;
  es.addEventListener("state", (e) => {
    if (ui.source !== es) return;
    ui.liveOk = true;
    ui.state = JSON.parse(e.data);
    render();
    flush();
  });
  es.onerror = async () => {
    if (ui.source !== es) return;
    ui.liveOk = false;
    let message = "This page lost its console (fnc-feedback --web): retrying.";
    if (es.readyState === EventSource.CLOSED) {
      // An HTTP error (unknown instance, service unreachable): ask why, then retry.
      try {
        const r = await fetch("/api/state?name=" + encodeURIComponent(name));
        if (!r.ok) message = (await r.json()).message;
      } catch (e) { /* the console itself is down */ }
      setTimeout(() => { if (ui.name === name && ui.source === es) connect(name); }, 1000);
    }
    showBanner(message, "down", ratingsNote());
  };
}

function ratingsNote() {
  return ui.outbox.length ? `${ui.outbox.length} rating(s) kept in this page until it can send them.`
    : "";
}

// ------------------------------------------------------------------ rating
function target() {
  if (ui.pinned !== null) return ui.pinned;
  const s = ui.state;
  if (!s) return null;
  if (s.steps && s.steps.length) return s.steps[0].seq;
  return s.info && Number.isInteger(s.info.seq) ? s.info.seq : null;
}

function rate(value, button) {
  if (!ui.name) { formError("choose an instance first"); return; }
  if (button) { button.classList.add("flash"); setTimeout(() => button.classList.remove("flash"), 120); }
  const channel = Number($("channel").value || 0);
  ui.outbox.push({ id: newId(), name: ui.name, value, channel, at_seq: target(),
                   time: Date.now() / 1000 });
  saveOutbox();
  formError(null);
  render();
  flush();
}

async function flush() {
  if (ui.sending || !ui.outbox.length) return;
  ui.sending = true;
  let delay = 0;
  try {
    while (ui.outbox.length) {
      const item = ui.outbox[0];
      const { id, name, value, channel, at_seq } = item;
      let r;
      try {
        r = await fetch("/api/rate", {
          method: "POST", headers: { "Content-Type": "application/json" },
          body: JSON.stringify({ id, name, value, channel, at_seq }),
        });
      } catch (e) {
        item.problem = "the console does not answer; kept, sent again";
        delay = 1000;
        break;
      }
      let answer = {};
      try { answer = await r.json(); } catch (e) { /* not JSON */ }
      if (r.status === 503) {
        item.problem = answer.message || "service unreachable; kept, sent again";
        delay = 1000;
        break;
      }
      ui.outbox = ui.outbox.filter((o) => o.id !== id);
      saveOutbox();
      if (r.ok) {
        ui.taken.set(id, answer);
      } else {
        ui.taken.set(id, { ...item, status: "refused",
                           reason: answer.message || ("HTTP " + r.status) });
        formError(answer.message || ("HTTP " + r.status));
      }
    }
  } finally {
    ui.sending = false;
    render();
  }
  if (delay) setTimeout(flush, delay);
}

function formError(message) {
  const p = $("form-error");
  p.hidden = !message;
  p.textContent = message || "";
}

// ------------------------------------------------------------------ drawing
function showBanner(text, kind, detail) {
  const b = $("banner");
  b.hidden = !text;
  b.replaceChildren(...(text ? [el("strong", {}, text)] : []),
                    ...(detail ? [el("span", { class: "detail" }, detail)] : []));
  b.className = "banner" + (kind === "warn" ? " warn" : "");
}

function render() {
  const s = ui.state;
  const conn = $("conn");
  if (!ui.name) {
    showBanner(null);
    conn.textContent = "no instance chosen";
    conn.className = "pill";
  } else if (s && ui.liveOk) {
    const info = s.info || {};
    if (!s.reachable) {
      showBanner("fnc service unreachable" + (s.down_since ? " since " + clock(s.down_since) : "")
        + ". Ratings you make are kept and sent when it is back.", "down",
        s.problem || "no reply");
    } else if (s.problem) {
      showBanner(s.problem, "warn");
    } else if (info.storage_error) {
      showBanner("storage error at the service: " + info.storage_error, "warn");
    } else {
      showBanner(null);
    }
    conn.textContent = s.reachable ? "live · service " + (info.service || "?") : "unreachable";
    conn.className = "pill " + (s.reachable ? "ok" : "down");
  }
  if (!ui.liveOk) { conn.textContent = ui.name ? "reconnecting…" : conn.textContent; }
  renderChannels(s);
  renderTarget();
  renderSteps(s);
  renderChart(s && s.prediction);
  renderInfo(s);
  renderEvents(s);
  renderRatings(s);
}

function renderChannels(s) {
  if (!s || ui.channelsFor === s.name) return;
  const sel = $("channel");
  const names = s.reward_names || [];
  sel.replaceChildren(...names.map((n, i) => el("option", { value: String(i) },
    n === String(i) ? n : `${i}: ${n}`)));
  ui.channelsFor = s.name;
}

function renderTarget() {
  const t = target();
  $("target-seq").textContent = t === null ? "–" : String(t);
  $("target-mode").textContent = ui.pinned !== null ? "(pinned: Esc follows the newest)"
    : t === null ? "(no step yet: rates the current trace)" : "(the newest)";
}

function renderSteps(s) {
  const body = $("steps").tBodies[0];
  const t = target();
  const rows = (s && s.steps || []).slice(0, STEPS_SHOWN).map((st) => {
    const feats = (st.active || []).map(([i, v]) => `f${i}=${fmt(v)}`).join("  ");
    const more = st.n_active > (st.active || []).length ? `  (+${st.n_active - st.active.length} more)` : "";
    const names = (s.reward_names || []);
    const rewards = st.rewards ? st.rewards.map((r, k) => `${names[k] ?? k}=${fmt(r)}`).join("  ") : "";
    const tr = el("tr", { "data-seq": String(st.seq), class: st.seq === t ? "target" : "" },
      el("td", {}, String(st.seq)),
      el("td", { class: "feat" }, st.active === null ? "(completion only)" : (feats || "(none)") + more),
      el("td", {}, (st.taken ? st.taken.join(", ") : "(waiting)") + (st.end ? " · episode ends" : "")),
      el("td", {}, rewards));
    return tr;
  });
  // Rebuilt only when what it shows changed: a row replaced between a click's press and
  // its release would lose the click (the page re-renders on every push).
  const shown = JSON.stringify([t, (s && s.reward_names) || [],
    (s && s.steps || []).slice(0, STEPS_SHOWN)]);
  if (body.dataset.shown === shown) return;
  body.dataset.shown = shown;
  body.replaceChildren(...rows);
}

// A row is pinned when it is pressed (one listener on the table body, not one a row): the
// row under the pointer then is the one the person saw, even while new steps shift the rows.
function pinPressed(e) {
  if (e.button !== 0) return;
  const tr = e.target.closest && e.target.closest("tr[data-seq]");
  if (!tr) return;
  ui.pinned = Number(tr.dataset.seq);
  render();
}

function renderChart(pred) {
  const c = $("chart");
  const dpr = window.devicePixelRatio || 1;
  const w = c.clientWidth || 560, h = c.clientHeight || 260;
  if (c.width !== Math.round(w * dpr)) { c.width = Math.round(w * dpr); c.height = Math.round(h * dpr); }
  const ctx = c.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  ctx.font = "12px system-ui, sans-serif";
  if (!pred) {
    ctx.fillStyle = "#687083";
    ctx.fillText(ui.name ? "waiting for a prediction…" : "choose an instance", 12, 24);
    c.dataset.seq = "";
    return;
  }
  const r = pred.rewards, u = pred.uncertainties, labels = pred.labels, n = r.length;
  let lo = Math.min(0, ...r.map((v, j) => v - u[j]));
  let hi = Math.max(0, ...r.map((v, j) => v + u[j]));
  if (hi - lo < 1e-12) { hi = lo + 1; }
  const padV = (hi - lo) * 0.08; lo -= padV; hi += padV;
  const L = 54, R = 12, T = 12, B = 34, pw = w - L - R, ph = h - T - B;
  const y = (v) => T + (hi - v) / (hi - lo) * ph;
  // grid and axis labels at round values
  ctx.strokeStyle = "#e1e4ea"; ctx.fillStyle = "#687083"; ctx.lineWidth = 1;
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  const { ticks, decimals } = niceTicks(lo, hi);
  for (const v of ticks) {
    ctx.beginPath(); ctx.moveTo(L, Math.round(y(v)) + .5); ctx.lineTo(w - R, Math.round(y(v)) + .5); ctx.stroke();
    ctx.fillText(v.toFixed(decimals), L - 6, y(v));
  }
  ctx.strokeStyle = "#1d2330";
  ctx.beginPath(); ctx.moveTo(L, Math.round(y(0)) + .5); ctx.lineTo(w - R, Math.round(y(0)) + .5); ctx.stroke();
  const slot = pw / n, bw = Math.min(56, slot * 0.6);
  ctx.textAlign = "center";
  for (let j = 0; j < n; j++) {
    const cx = L + slot * (j + 0.5);
    const internal = j >= n - 2;
    ctx.fillStyle = internal ? "#a3a9b6" : "#2f6fdb";
    const top = Math.min(y(r[j]), y(0)), height = Math.max(1, Math.abs(y(r[j]) - y(0)));
    ctx.fillRect(cx - bw / 2, top, bw, height);
    // uncertainty whisker
    ctx.strokeStyle = "#1d2330"; ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(cx, y(r[j] - u[j])); ctx.lineTo(cx, y(r[j] + u[j]));
    ctx.moveTo(cx - 6, y(r[j] + u[j])); ctx.lineTo(cx + 6, y(r[j] + u[j]));
    ctx.moveTo(cx - 6, y(r[j] - u[j])); ctx.lineTo(cx + 6, y(r[j] - u[j]));
    ctx.stroke(); ctx.lineWidth = 1;
    ctx.fillStyle = "#1d2330"; ctx.textBaseline = "top";
    ctx.fillText(labels[j], cx, h - B + 6);
    ctx.fillStyle = "#687083";
    ctx.fillText(`${fmt(r[j])} ± ${fmt(u[j])}`, cx, h - B + 20);
    ctx.textBaseline = "middle";
  }
  c.dataset.seq = pred.seq === null ? "none" : String(pred.seq);
  c.dataset.draws = String(Number(c.dataset.draws || 0) + 1);
  window.fncChart = { seq: pred.seq, labels, rewards: r, uncertainties: u };
  $("chart-seq").textContent = pred.seq === null ? "(no step yet)" : `(after step ${pred.seq})`;
}

function niceTicks(lo, hi) {
  const rough = (hi - lo) / 5;
  const mag = Math.pow(10, Math.floor(Math.log10(rough)));
  const f = rough / mag;
  const step = (f >= 7.5 ? 10 : f >= 3.5 ? 5 : f >= 1.5 ? 2 : 1) * mag;
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    ticks.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return { ticks, decimals: Math.max(0, -Math.floor(Math.log10(step))) };
}

function renderInfo(s) {
  const dl = $("info");
  if (!s || !s.info) { dl.replaceChildren(); return; }
  const i = s.info, c = i.counters || {};
  const items = [
    ["M × N × K", `${i.n_features} × ${i.n_actions} × ${i.n_rewards}`],
    ["last step", fmt(i.seq) + (i.pending ? " (waiting for its action)" : "")],
    ["durable up to", fmt(i.durable_seq)],
    ["steps · feedback", `${fmt(c.steps)} · ${fmt(c.feedback)}`],
    ["rejected · duplicates", `${fmt(c.rejected)} · ${fmt(c.duplicates)}`],
  ];
  dl.replaceChildren(...items.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
}

function renderEvents(s) {
  const list = $("events");
  const events = (s && s.events || []).slice().reverse();
  if (!events.length) {
    list.replaceChildren(el("li", { class: "muted" }, "no events yet"));
    return;
  }
  list.replaceChildren(...events.map((e) => {
    const detail = e.kind === "durable"
      ? `durable up to step ${fmt(e.durable_seq)}${e.count > 1 ? ` (${e.count} updates)` : ""}`
      : e.reason;
    return el("li", { "data-kind": e.kind }, el("span", { class: "t" }, clock(e.time)),
      el("span", { class: "k " + e.kind }, e.kind), el("span", {}, detail));
  }));
}

function renderRatings(s) {
  const byId = new Map();
  for (const r of (s && s.ratings) || []) byId.set(r.id, r);
  for (const [id, a] of ui.taken) {
    if (byId.has(id)) ui.taken.delete(id); else if (a.name === ui.name) byId.set(id, a);
  }
  // Still in the outbox but listed by the console: it took it, only the answer was lost
  // (the page sends it again until it gets one; the console takes an id once).
  const waiting = ui.outbox.filter((o) => o.name === ui.name && !byId.has(o.id))
    .map((o) => ({ ...o, status: "pending", reason: o.problem }));
  const all = [...waiting.reverse(), ...Array.from(byId.values())
    .sort((a, b) => (b.time || 0) - (a.time || 0))].slice(0, 30);
  const names = (s && s.reward_names) || [];
  $("ratings-empty").hidden = all.length > 0;
  $("ratings").replaceChildren(...all.map((r) => el("li", { "data-id": r.id, "data-status": r.status },
    el("span", { class: "v" }, fmtValue(r.value)),
    el("span", {}, `${r.at_seq === null || r.at_seq === undefined ? "current trace" : "step " + r.at_seq}`
      + ` · ${names[r.channel] ?? r.channel}`),
    el("span", { class: "status " + r.status }, r.status),
    el("span", { class: "muted small" }, r.reason || ""))));
}

// ------------------------------------------------------------------ wiring
function onKey(e) {
  const tag = (e.target && e.target.tagName) || "";
  if (["INPUT", "SELECT", "TEXTAREA"].includes(tag) || e.ctrlKey || e.metaKey || e.altKey) return;
  let value = null, button = null;
  if (e.key === "1" || e.key === "+" || e.key === "ArrowUp") { value = 1; button = $("rate-plus"); }
  else if (e.key === "0") { value = 0; button = $("rate-zero"); }
  else if (e.key === "-" || e.key === "ArrowDown") { value = -1; button = $("rate-minus"); }
  else if (e.key === "Escape") { ui.pinned = null; render(); e.preventDefault(); return; }
  if (value === null) return;
  e.preventDefault();
  rate(value, button);
}

function init() {
  // A choice made, the keys rate again (a focused select would take the arrows).
  $("instance").addEventListener("change", (e) => { choose(e.target.value); e.target.blur(); });
  $("channel").addEventListener("change", (e) => e.target.blur());
  $("rate-plus").addEventListener("click", (e) => rate(1, e.currentTarget));
  $("rate-zero").addEventListener("click", (e) => rate(0, e.currentTarget));
  $("rate-minus").addEventListener("click", (e) => rate(-1, e.currentTarget));
  $("custom").addEventListener("submit", (e) => {
    e.preventDefault();
    const text = $("value").value.trim();
    const value = Number(text);
    if (text === "" || !Number.isFinite(value)) {
      formError(`value: expected a number, got ${JSON.stringify(text)}`);
      return;
    }
    rate(value, null);
  });
  $("steps").tBodies[0].addEventListener("pointerdown", pinPressed);
  document.addEventListener("keydown", onKey);
  window.addEventListener("resize", () => renderChart(ui.state && ui.state.prediction));
  const wanted = new URL(window.location).searchParams.get("name");
  if (wanted) choose(wanted);
  refreshInstances();
  setInterval(refreshInstances, 3000);
  render();
  flush();  // ratings a previous page kept
}

document.addEventListener("DOMContentLoaded", init);
