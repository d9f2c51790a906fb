// calsvc console: fills the page shells from the JSON API and keeps them live over server-sent events.
// No framework, nothing loaded from anywhere but the console itself.
"use strict";

const body = document.body;
const PAGE = body.dataset.page;
const CELL = body.dataset.cell || null;
const CAMPAIGN = body.dataset.campaign || null;
const CSRF = (document.querySelector('meta[name="csrf"]') || {}).content || "";
const MM = 1000;

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") node.className = v;
    else if (k.startsWith("data-")) node.setAttribute(k, v);
    else node[k] = v;
  }
  for (const c of children) if (c !== null && c !== undefined) node.append(c instanceof Node ? c : String(c));
  return node;
}

function toast(text, bad) {
  const t = document.getElementById("toast");
  if (!t) return;
  t.textContent = text;
  t.className = bad ? "show bad" : "show";
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.className = ""; }, bad ? 8000 : 4000);
}

async function getJSON(url) {
  const r = await fetch(url, {credentials: "same-origin", headers: {accept: "application/json"}});
  if (r.status === 401) { location.href = "/login?next=" + encodeURIComponent(location.pathname); throw new Error("signed out"); }
  const data = await r.json().catch(() => ({error: r.statusText}));
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

async function postJSON(url, payload) {
  const r = await fetch(url, {method: "POST", credentials: "same-origin",
    headers: {"content-type": "application/json", "x-csrf-token": CSRF}, body: JSON.stringify(payload || {})});
  const data = await r.json().catch(() => ({error: r.statusText}));
  if (!r.ok) throw Object.assign(new Error(data.error || r.statusText), {status: r.status, data});
  return data;
}

const mm = (v) => (v * MM).toFixed(3);
const when = (t) => new Date(t * 1000).toLocaleString();
const badge = (status) => el("span", {class: "badge status-" + status}, status);

// --- live stream -----------------------------------------------------------------------------
const handlers = {};
function live(onHello) {
  const url = "/api/events" + (CELL ? "?cell=" + encodeURIComponent(CELL) : "");
  const conn = document.getElementById("conn");
  const source = new EventSource(url);
  source.addEventListener("hello", () => { if (conn) conn.className = "conn on"; onHello(); });
  source.onerror = () => { if (conn) conn.className = "conn off"; };
  for (const kind of ["state", "progress", "document", "alive"]) {
    source.addEventListener(kind, (e) => { const h = handlers[kind]; if (h) h(JSON.parse(e.data)); });
  }
  window.addEventListener("beforeunload", () => source.close());
}

// --- e-stop (everyone signed in) -------------------------------------------------------------
const estop = document.getElementById("estop");
if (estop) {
  estop.addEventListener("click", async () => {
    estop.classList.add("pressed");
    try {
      const r = await postJSON("/api/estop", CELL ? {cells: [CELL]} : {});
      toast("E-STOP: " + r.cells.map((c) => c.cell + ": " + c.message).join("; "));
    } catch (e) {
      const cells = e.data && e.data.cells ? e.data.cells.map((c) => c.cell + ": " + c.message).join("; ") : e.message;
      toast("E-STOP NOT CONFIRMED: " + cells, true);
    } finally {
      setTimeout(() => estop.classList.remove("pressed"), 600);
    }
  });
}

// --- cells page ------------------------------------------------------------------------------
function deviceTable(devices) {
  const rows = devices.map((d) => el("tr", {class: "dev-" + d.state},
    el("td", {}, d.name), el("td", {}, d.kind), el("td", {}, d.driver), el("td", {}, badge(d.state)),
    el("td", {}, d.message || "")));
  return el("table", {class: "list devices"},
    el("thead", {}, el("tr", {}, ...["device", "kind", "driver", "state", "message"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...rows));
}

function cellCard(cell, state, error) {
  const card = el("article", {class: "card cell", id: "cell-" + cell, "data-cell": cell});
  card.append(el("h2", {}, el("a", {href: "/cells/" + cell}, cell), " ",
    state ? badge(state.state) : badge("no-reply")));
  if (error) card.append(el("p", {class: "error"}, error));
  if (state) {
    if (state.message) card.append(el("p", {class: "reason"}, state.message));
    const facts = el("p", {class: "facts"});
    if (state.campaign) facts.append("campaign ", el("a", {href: `/cells/${cell}/campaigns/${state.campaign}`}, state.campaign), " · ");
    facts.append("calibration in use: " + (state.calibrated || "none (nominal model)"));
    card.append(facts, deviceTable(state.devices));
  }
  return card;
}

function cellsPage() {
  const box = document.getElementById("cells");
  const refresh = async () => {
    try {
      const data = await getJSON("/api/cells");
      box.replaceChildren(...data.cells.map((c) => cellCard(c.cell, c.state, c.error)));
      if (!data.cells.length) box.replaceChildren(el("p", {class: "muted"}, "no cell is alive on the mesh"));
    } catch (e) { box.replaceChildren(el("p", {class: "error"}, e.message)); }
  };
  handlers.state = (s) => {
    const old = document.getElementById("cell-" + s.cell);
    const card = cellCard(s.cell, s, "");
    if (old) old.replaceWith(card); else { box.querySelector(".muted")?.remove(); box.append(card); }
  };
  handlers.alive = (a) => { if (!a.device && !a.alive) document.getElementById("cell-" + a.cell)?.remove(); };
  live(refresh);
}

// --- campaign list page ----------------------------------------------------------------------
function campaignsPage() {
  const tbody = document.getElementById("campaigns");
  const stateBox = document.getElementById("cell-state");
  const refresh = async () => {
    try {
      const data = await getJSON(`/api/cells/${CELL}/campaigns`);
      const rows = data.campaigns.slice().reverse().map((c) => {
        const val = c.statistics && c.statistics.validation;
        return el("tr", {"data-campaign": c.id},
          el("td", {}, el("a", {href: `/cells/${CELL}/campaigns/${c.id}`}, c.id)), el("td", {}, c.name),
          el("td", {}, badge(c.status)), el("td", {class: "reason"}, c.reason),
          el("td", {class: "num"}, `${c.measured}/${c.total} measured, ${c.skipped} skipped`),
          el("td", {class: "num"}, val ? mm(val.after.mean) + " mm mean" : ""),
          el("td", {}, when(c.updated)));
      });
      tbody.replaceChildren(...rows);
      if (!rows.length) tbody.replaceChildren(el("tr", {}, el("td", {colSpan: 7, class: "muted"}, "no campaigns yet")));
    } catch (e) { tbody.replaceChildren(el("tr", {}, el("td", {colSpan: 7, class: "error"}, e.message))); }
  };
  let last = {};
  handlers.state = (s) => { stateBox.replaceChildren(cellCard(s.cell, s, "")); };
  handlers.progress = (p) => { if (last[p.campaign] !== p.status) { last[p.campaign] = p.status; refresh(); } };
  const form = document.getElementById("start-form");
  if (form) {
    form.addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = new FormData(form);
      const payload = {plan: f.get("plan"), count: f.get("count"), validation: f.get("validation"),
                       seed: f.get("seed"), verify: f.get("verify"), iso9283: f.get("iso9283"), name: f.get("name"),
                       identify: form.identify.checked};
      const file = form.poses.files[0], targets = form.targets.files[0];
      if (payload.plan === "file" && file) { payload.poses_csv = await file.text(); payload.poses_name = file.name; }
      if (targets) { payload.targets_csv = await targets.text(); payload.targets_name = targets.name; }
      const button = document.getElementById("start");
      button.disabled = true;
      try {
        const info = await postJSON(`/api/cells/${CELL}/campaigns`, payload);
        location.href = `/cells/${CELL}/campaigns/${info.id}`;
      } catch (e) { toast("not started: " + e.message, true); button.disabled = false; }
    });
  }
  live(async () => {
    refresh();
    try { const s = await getJSON("/api/cells"); const c = s.cells.find((x) => x.cell === CELL);
      stateBox.replaceChildren(cellCard(CELL, c ? c.state : null, c ? c.error : "the cell is not alive")); } catch (e) { /* shown by refresh */ }
  });
}

// --- live campaign page ----------------------------------------------------------------------
const FINAL = ["done", "aborted", "failed"];

function chart(svg, points, after) {
  const W = 800, H = 290, L = 60, R = 20, T = 10, B = 62;  // legend under the axis
  const pts = points.filter((p) => p.live_error);
  const total = Math.max(1, ...points.map((p) => p.total || 0));
  const afterVals = after ? Object.values(after).flatMap((s) => [s.mean, s.max]) : [];
  const values = [...pts.map((p) => p.live_error.max), ...afterVals];
  const ymax = values.length ? Math.max(1e-6, ...values) * 1.1 : 1e-3;
  const x = (d) => L + (W - L - R) * d / total, y = (v) => T + (H - T - B) * (1 - v / ymax);
  const ns = "http://www.w3.org/2000/svg";
  const s = (tag, attrs, text) => { const n = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v); if (text !== undefined) n.textContent = text; return n; };
  const nodes = [s("rect", {x: L, y: T, width: W - L - R, height: H - T - B, class: "plot"})];
  for (let i = 0; i <= 4; i++) {
    const v = ymax * i / 4;
    nodes.push(s("line", {x1: L, x2: W - R, y1: y(v), y2: y(v), class: "grid"}),
               s("text", {x: L - 6, y: y(v) + 4, class: "tick", "text-anchor": "end"}, mm(v)));
  }
  nodes.push(s("text", {x: 14, y: T + (H - T - B) / 2, class: "axis", transform: `rotate(-90 14 ${T + (H - T - B) / 2})`,
                        "text-anchor": "middle"}, "error (mm)"),
             s("text", {x: L + (W - L - R) / 2, y: H - B + 30, class: "axis", "text-anchor": "middle"}, `poses done (of ${total})`));
  for (const [key, cls] of [["mean", "mean"], ["max", "max"]]) {
    if (pts.length) nodes.push(s("polyline", {class: "line " + cls, points: pts.map((p) => `${x(p.done)},${y(p.live_error[key])}`).join(" ")}));
    if (pts.length <= 300) for (const p of pts) nodes.push(s("circle", {class: "dot " + cls, cx: x(p.done), cy: y(p.live_error[key]), r: 2.5}));
  }
  if (after) {
    Object.entries(after).forEach(([set, st], i) => {
      nodes.push(s("line", {class: "after set-" + i, x1: L, x2: W - R, y1: y(st.mean), y2: y(st.mean)}),
                 s("line", {class: "after set-" + i, x1: L + 240 + 240 * i, x2: L + 262 + 240 * i, y1: H - 12, y2: H - 12}),
                 s("text", {class: "legend after-label set-" + i, x: L + 268 + 240 * i, y: H - 8},
                   `after, ${set}: ${mm(st.mean)} mm mean`));
    });
  }
  if (!values.length) nodes.push(s("text", {x: L + (W - L - R) / 2, y: T + (H - T - B) / 2, class: "axis",
    "text-anchor": "middle"}, "the first figure comes with the 4th measured calibration pose"));
  nodes.push(s("text", {x: L, y: H - 8, class: "legend mean"}, "● nominal, mean"),
             s("text", {x: L + 120, y: H - 8, class: "legend max"}, "● nominal, max"));
  svg.replaceChildren(...nodes);
  svg.dataset.points = String(pts.length);
}

function campaignPage() {
  const $ = (id) => document.getElementById(id);
  let points = [], after = null, status = "", skipped = new Map(), faults = [];
  const show = (p) => {
    status = p.status;
    $("status").replaceChildren(badge(p.status));
    $("status").dataset.status = p.status;
    $("reason").textContent = p.reason || "";
    $("progress-text").textContent = `${p.done}/${p.total}`;
    $("progress-text").dataset.done = String(p.done);
    $("bar").style.width = (p.total ? 100 * p.done / p.total : 0) + "%";
    $("counts").textContent = `${p.measured} measured, ${p.skipped} skipped`;
    $("results-link").hidden = !FINAL.includes(p.status);
    for (const id of ["pause", "resume", "abort"]) {
      const b = $(id); if (!b) continue;
      b.disabled = FINAL.includes(p.status) || (id === "pause" && p.status !== "running")
        || (id === "resume" && p.status !== "paused") || (id === "abort" && p.status === "identifying");
    }
    if (p.status === "paused" && p.reason && !faults.includes(p.reason) && !/requested|by request|console/.test(p.reason)) {
      faults.push(p.reason); drawFaults();
    }
  };
  const drawErrors = (stats, live) => {
    const rows = [];
    if (live && !stats) rows.push(el("tr", {}, el("td", {}, "calibration so far"), el("td", {}, "nominal"),
      el("td", {class: "num"}, mm(live.mean)), el("td", {class: "num"}, mm(live.max)), el("td", {class: "num"}, live.count)));
    for (const [set, phases] of Object.entries(stats || {})) {
      for (const phase of ["before", "after"]) if (phases[phase]) rows.push(el("tr", {class: "final"}, el("td", {}, set),
        el("td", {}, phase), el("td", {class: "num"}, mm(phases[phase].mean)), el("td", {class: "num"}, mm(phases[phase].max)),
        el("td", {class: "num"}, phases[phase].count)));
    }
    $("errors").replaceChildren(...rows);
  };
  const drawSkipped = () => {
    const rows = [...skipped.values()].sort((a, b) => a.idx - b.idx).map((s) => el("tr", {},
      el("td", {class: "num"}, s.idx), el("td", {}, s.set), el("td", {}, s.region), el("td", {class: "reason"}, s.reason)));
    $("skipped").replaceChildren(...(rows.length ? rows : [el("tr", {}, el("td", {colSpan: 4, class: "muted"}, "none"))]));
  };
  const drawFaults = (devices) => {
    const items = faults.map((f) => el("li", {class: "fault"}, f));
    // Device states (calsvc.plugins): robots idle/moving/stopped/fault/disconnected, instruments ready/busy/fault/...
    for (const d of devices || []) if (["fault", "disconnected", "error"].includes(d.state) || d.message) {
      items.push(el("li", {class: "fault"}, `${d.name} (${d.driver}): ${d.state}${d.message ? " — " + d.message : ""}`));
    }
    $("faults").replaceChildren(...(items.length ? items : [el("li", {class: "muted"}, "none")]));
    if (devices) $("devices").replaceChildren(deviceTable(devices));
  };
  const refresh = async () => {
    try {
      const data = await getJSON(`/api/cells/${CELL}/campaigns/${CAMPAIGN}`);
      const c = data.campaign;
      points = data.history.slice();
      const lastPoint = points[points.length - 1];
      show({status: c.status, reason: c.reason, total: c.total, done: c.measured + c.skipped, measured: c.measured, skipped: c.skipped});
      skipped = new Map(data.poses.filter((p) => p.status === "skipped").map((p) => [p.idx, p]));
      if (c.statistics) after = Object.fromEntries(Object.entries(c.statistics).map(([k, v]) => [k, v.after]));
      drawErrors(c.statistics, lastPoint && lastPoint.live_error);
      drawSkipped();
      if (data.state) drawFaults(data.state.devices);
      chart($("chart"), points, after);
    } catch (e) { toast(e.message, true); }
  };
  handlers.progress = (p) => {
    if (p.campaign !== CAMPAIGN) return;
    if (points.length >= 4000) points = points.filter((_, i) => i % 2 === 0);  // a long campaign: the whole curve, thinner
    points.push({done: p.done, total: p.total, pose: p.pose, status: p.status, live_error: p.live_error, after: p.after});
    if (p.after) after = p.after;
    show(p);
    drawErrors(null, p.live_error);
    chart($("chart"), points, after);
    if (FINAL.includes(p.status)) refresh();
  };
  handlers.document = (d) => {
    if (d.campaign !== CAMPAIGN || d.kind !== "event" || d.body.status !== "skipped") return;
    skipped.set(d.body.pose, {idx: d.body.pose, set: d.body.set, region: d.body.region, reason: d.body.reason});
    drawSkipped();
  };
  handlers.state = (s) => drawFaults(s.devices);
  for (const id of ["pause", "resume", "abort"]) {
    const b = document.getElementById(id);
    if (!b) continue;
    b.addEventListener("click", async () => {
      if (id === "abort" && !confirm(`Abort campaign ${CAMPAIGN}? The robot stops and the campaign cannot be resumed.`)) return;
      b.disabled = true;
      try { const info = await postJSON(`/api/cells/${CELL}/campaigns/${CAMPAIGN}/${id}`); toast(`${id}: ${info.status}`);
        show({...info, done: info.measured + info.skipped}); }
      catch (e) { toast(`${id} refused: ${e.message}`, true); b.disabled = false; }
    });
  }
  live(refresh);
}

if (PAGE === "cells") cellsPage();
else if (PAGE === "campaigns") campaignsPage();
else if (PAGE === "campaign") campaignPage();
