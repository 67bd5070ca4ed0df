// The live view: rows of the loop's decimated log over a WebSocket, drawn with uPlot.
// window.live holds what the page got (the tests read it).
"use strict";
const live = window.live = {info: null, rows: [], events: [], end: null, refused: [],
                            draws: 0, connected: false};
const WINDOW_S = 10;           // the scrolling window while the run goes on
const DRAW_MS = 40;            // 25 Hz redraws
const token = new URLSearchParams(location.search).get("token") || "";
let charts = [], dirty = false, ws = null, col = {};

function $(id) { return document.getElementById(id); }

function limitLines(limit) {    // dashed red lines at +-limit (the safety bounds)
  return (u) => {
    if (!(limit > 0)) return;
    const ctx = u.ctx;
    ctx.save();
    ctx.strokeStyle = "#c00"; ctx.setLineDash([6, 4]); ctx.lineWidth = 1;
    for (const v of [limit, -limit]) {
      const y = Math.round(u.valToPos(v, "y", true));
      ctx.beginPath(); ctx.moveTo(u.bbox.left, y); ctx.lineTo(u.bbox.left + u.bbox.width, y);
      ctx.stroke();
    }
    ctx.restore();
  };
}

function makeCharts(info) {
  const b = info.bounds || {};
  const width = Math.max(400, $("charts").clientWidth - 10);
  const specs = [
    {title: "pole angle from upright [deg] (limit while balancing)", limit: b.theta_deg,
     series: [{label: "theta [deg]", stroke: "#1f77b4"}]},
    {title: "cart position [m] (soft limits)", limit: b.x,
     series: [{label: "x [m]", stroke: "#1f77b4"}]},
    {title: "force [N] (amplifier saturation)", limit: b.u,
     series: [{label: "u asked [N]", stroke: "#ff7f0e"}, {label: "u applied [N]", stroke: "#1f77b4"}]},
    {title: "lateness [us] and overruns", limit: 0,
     series: [{label: "lateness [us]", stroke: "#2ca02c"}, {label: "overruns", stroke: "#d62728", scale: "n"}]},
  ];
  const el = $("charts");
  el.innerHTML = "";
  charts = specs.map((s) => {
    const opts = {
      title: s.title, width: width, height: 150,
      scales: {x: {time: false}, y: {range: (u, lo, hi) => {
        const l = s.limit > 0 ? 1.1 * s.limit : 0;
        lo = Math.min(lo, -l); hi = Math.max(hi, l);
        if (lo === hi) { lo -= 1; hi += 1; }
        return [lo, hi];
      }}},
      axes: [{label: "t [s]", size: 30, labelSize: 14},
             s.limit > 0 ? {size: 55, splits: () => [-s.limit, -s.limit / 2, 0, s.limit / 2, s.limit],
                            values: (u, vals) => vals.map((v) => +v.toFixed(2))}
                         : {size: 55}].concat(s.series.some((x) => x.scale === "n") ?
            [{scale: "n", side: 1, grid: {show: false}}] : []),
      series: [{label: "t [s]"}].concat(s.series.map((x) => ({width: 1, ...x}))),
      hooks: {draw: [limitLines(s.limit)]},
      legend: {live: false},
    };
    return new uPlot(opts, [[], ...s.series.map(() => [])], el);
  });
}

function indexFields(fields) { fields.forEach((f, i) => { col[f] = i; }); }

function tuneRow(name, g) {
  const tr = document.createElement("tr");
  tr.id = "gain_" + name;
  const range = (g[1] === null ? "" : "min " + g[1]) + (g[2] === null ? "" : " max " + g[2]);
  tr.innerHTML = `<td title="${range}">${name}${g[3] ? " [" + g[3] + "]" : ""}</td>` +
    `<td class="runs">${g[0]}</td><td><input type="number" step="any" value="${g[0]}"></td>` +
    `<td><button>set</button></td>`;
  tr.querySelector("button").onclick = () => {
    const v = Number(tr.querySelector("input").value);
    send({type: "tune", name: name, value: v});
    $("tune_message").textContent = `asked ${name} = ${v}`;
    $("tune_message").className = "note";
  };
  return tr;
}

function showGains(tunable) {
  const body = $("gains").querySelector("tbody");
  body.innerHTML = "";
  for (const [name, g] of Object.entries(tunable || {})) body.appendChild(tuneRow(name, g));
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN && !live.end) ws.send(JSON.stringify(obj));
}

function onEvent(e) {
  live.events.push(e);
  if (e.type === "gains") {                 // the FMU is initialized: what it runs
    live.info.tunable = e.tunable;
    showGains(e.tunable);
    $("title").textContent = e.title;
    return;
  }
  if (e.type !== "tune") return;
  const li = document.createElement("li");
  if (e.ok) {
    li.textContent = `t=${e.t.toFixed(3)} s: ${e.name} ${e.old} -> ${e.new}`;
    const row = $("gain_" + e.name);
    if (row) row.querySelector(".runs").textContent = e.new;
    $("tune_message").textContent = `${e.name} = ${e.new} runs from t=${e.t.toFixed(3)} s`;
    $("tune_message").className = "note";
  } else {
    li.textContent = `t=${e.t.toFixed(3)} s: ${e.name} = ${e.requested} refused: ${e.message}`;
    li.className = "refused";
    $("tune_message").textContent = `refused: ${e.message}`;
    $("tune_message").className = "refused";
  }
  $("changes").appendChild(li);
}

function onEnd(end) {
  live.end = end;
  $("stop").hidden = false;
  $("stop_reason").textContent = end.stop_reason;
  $("disarm").disabled = true;
  $("view").textContent = "whole run (frozen)";
  for (const t of end.tunes || []) {
    if (!live.events.some((e) => e.type === "tune" && e.k === t.k && e.name === t.name))
      onEvent({type: "tune", ok: true, ...t});
  }
  for (const t of end.refused || []) {
    if (!live.events.some((e) => e.type === "tune" && e.k === t.k && e.name === t.name))
      onEvent({type: "tune", ok: false, ...t});
  }
  dirty = true;
}

function draw() {
  if (!dirty || !charts.length) return;
  dirty = false;
  const rows = live.rows;
  let first = 0;
  if (!live.end && rows.length) {       // the last WINDOW_S seconds
    const tEnd = rows[rows.length - 1][col.t];
    let lo = 0, hi = rows.length;
    while (lo < hi) { const m = (lo + hi) >> 1; if (rows[m][col.t] < tEnd - WINDOW_S) lo = m + 1; else hi = m; }
    first = lo;
  }
  const view = rows.slice(first);
  const t = view.map((r) => r[col.t]);
  const pick = (name, f) => view.map((r) => f ? f(r[col[name]]) : r[col[name]]);
  const deg = (v) => v * 180 / Math.PI;
  const data = [
    [t, pick("theta", deg)],
    [t, pick("x")],
    [t, pick("u"), pick("u_applied")],
    [t, pick("lateness_us"), pick("overruns")],
  ];
  charts.forEach((c, i) => c.setData(data[i]));
  live.draws += 1;
  if (rows.length) {
    const r = rows[rows.length - 1];
    $("t").textContent = r[col.t].toFixed(2);
    $("mode").textContent = live.info.rate === null ? "-" :
                            r[col.balance] ? "balance" : "swing-up";
    $("lateness").textContent = r[col.lateness_us].toFixed(0);
    $("overruns").textContent = r[col.overruns];
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(token)}`);
  ws.onopen = () => { live.connected = true; $("link").textContent = "connected"; };
  ws.onclose = () => {
    live.connected = false;
    $("link").textContent = live.end ? "run ended; server closed" : "disconnected";
  };
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "hello") {
      live.info = msg.info;
      indexFields(msg.info.fields);
      $("title").textContent = msg.info.title || "cartpole live view";
      $("remote").hidden = !msg.info.remote;
      showGains(msg.info.tunable);
      makeCharts(msg.info);
    } else if (msg.type === "data") {
      for (const r of msg.rows) live.rows.push(r);
      for (const e of msg.events) onEvent(e);
      dirty = true;
    } else if (msg.type === "end") {
      onEnd(msg);
    } else if (msg.type === "refused") {
      live.refused.push(msg);
      $("tune_message").textContent = `refused: ${msg.message}`;
      $("tune_message").className = "refused";
    }
  };
}

$("disarm").onclick = () => { send({type: "disarm"}); $("disarm").textContent = "DISARM sent"; };
setInterval(draw, DRAW_MS);
connect();
