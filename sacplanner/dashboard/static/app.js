// The fleet dashboard's page: the map with every robot (Plotly), the robots' and services'
// tables, round-trip and load charts, all redrawn from the state the server pushes over
// its WebSocket; a click on the map sends a goal to the selected robot when allowed.
"use strict";

const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                 "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const BLANK_CELL_M = 0.25;   // grid of the clickable area when there is no map
const BLANK_MARGIN_M = 5.0;  // around the robots, without a map
const BUDGET_MS = 150;       // the watchdog's max command age: drawn on the charts

const dash = { config: null, map: null, fleet: null, selected: null, blank: null, order: [] };
window.dashboard = dash;

function colourOf(id) {
  if (!dash.order.includes(id)) dash.order.push(id);
  return COLOURS[dash.order.indexOf(id) % COLOURS.length];
}

function say(text) {
  document.getElementById("message").textContent = text;
}

async function start() {
  dash.config = await (await fetch("/api/config")).json();
  dash.map = await (await fetch("/api/map")).json();
  document.getElementById("map-hint").textContent = dash.config.allow_goals
    ? "Click on the map to send the selected robot a goal there."
    : "Goals from the map are off (start the dashboard with --allow-goals).";
  drawMap();
  document.getElementById("map").on("plotly_click", onMapClick);
  connect();
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss://" : "ws://";
  const ws = new WebSocket(scheme + location.host + "/ws");
  const status = document.getElementById("connection");
  ws.onopen = () => { status.textContent = "live"; status.className = "ok"; };
  ws.onmessage = (event) => { dash.fleet = JSON.parse(event.data); update(); };
  ws.onclose = () => {
    status.textContent = "reconnecting";
    status.className = "bad";
    setTimeout(connect, 1000);
  };
}

// --- the map ---------------------------------------------------------------------------

function blankGrid() {
  // Without a map: an empty clickable grid around the robots, grown when they leave it.
  const poses = ((dash.fleet && dash.fleet.robots) || []).filter((r) => r.pose).map((r) => r.pose);
  const xs = poses.map((p) => p[0]), ys = poses.map((p) => p[1]);
  const snap = (v, down) => (down ? Math.floor(v / 5) : Math.ceil(v / 5)) * 5;
  const box = poses.length
    ? [snap(Math.min(...xs) - BLANK_MARGIN_M, true), snap(Math.max(...xs) + BLANK_MARGIN_M, false),
       snap(Math.min(...ys) - BLANK_MARGIN_M, true), snap(Math.max(...ys) + BLANK_MARGIN_M, false)]
    : [-10, 10, -10, 10];
  const old = dash.blank;
  if (old && old.box[0] <= box[0] && old.box[1] >= box[1] && old.box[2] <= box[2] && old.box[3] >= box[3]) {
    return old;
  }
  const nx = Math.round((box[1] - box[0]) / BLANK_CELL_M), ny = Math.round((box[3] - box[2]) / BLANK_CELL_M);
  const z = Array.from({ length: ny }, () => new Array(nx).fill(0));
  dash.blank = { box, z, x0: box[0] + BLANK_CELL_M / 2, y0: box[2] + BLANK_CELL_M / 2, cell: BLANK_CELL_M };
  return dash.blank;
}

function mapTrace() {
  const m = dash.map || blankGrid();
  return {
    type: "heatmap", z: m.occupied || m.z, x0: m.x0, dx: m.cell, y0: m.y0, dy: m.cell,
    zmin: 0, zmax: 1, showscale: false, colorscale: [[0, "#ffffff"], [1, "#37474f"]],
    hovertemplate: "(%{x:.2f}, %{y:.2f})<extra></extra>", name: "map", showlegend: false,
  };
}

function footprint(pose) {
  const [x, y, yaw] = pose;
  const l = dash.config.footprint.length / 2, w = dash.config.footprint.width / 2;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  const corners = [[l, w], [-l, w], [-l, -w], [l, -w], [l, w], [l + 0.12, 0], [l, -w]];
  return { x: corners.map(([a, b]) => x + c * a - s * b), y: corners.map(([a, b]) => y + s * a + c * b) };
}

function robotTraces(robot) {
  const colour = colourOf(robot.id);
  const common = { hoverinfo: "skip", legendgroup: robot.id, showlegend: false };
  const xy = (points) => ({ x: points.map((p) => p[0]), y: points.map((p) => p[1]) });
  const traces = [
    { ...common, ...xy(robot.trail), type: "scatter", mode: "lines", line: { color: colour, width: 1.5 }, opacity: 0.6 },
    { ...common, ...xy(robot.plan), type: "scatter", mode: "lines", line: { color: colour, width: 1, dash: "dot" } },
    { ...common, ...xy(robot.waypoints), type: "scatter", mode: "markers", marker: { color: colour, size: 5, symbol: "circle-open" } },
  ];
  if (robot.waypoint) {
    traces.push({ ...common, x: [robot.waypoint[0]], y: [robot.waypoint[1]], type: "scatter", mode: "markers",
                  marker: { color: colour, size: 11, symbol: "diamond", line: { color: "#000", width: 1 } } });
  }
  if (robot.goal) {
    traces.push({ ...common, x: [robot.goal[0]], y: [robot.goal[1]], type: "scatter", mode: "markers",
                  marker: { color: colour, size: 14, symbol: "star", line: { color: "#000", width: 1 } } });
  }
  if (robot.pose) {
    const selected = robot.id === dash.selected;
    traces.push({ ...common, ...footprint(robot.pose), type: "scatter", mode: "lines", fill: "toself",
                  fillcolor: colour, line: { color: selected ? "#000" : colour, width: selected ? 3 : 1 },
                  name: robot.id, showlegend: true });
    traces.push({ ...common, x: [robot.pose[0]], y: [robot.pose[1] + 0.45], type: "scatter", mode: "text",
                  text: [robot.id], textfont: { color: colour, size: 12 } });
  }
  return traces;
}

function drawMap() {
  const robots = (dash.fleet && dash.fleet.robots) || [];
  const layout = {
    margin: { l: 40, r: 10, t: 10, b: 30 },
    xaxis: { title: "x (m)", constrain: "domain" },
    yaxis: { title: "y (m)", scaleanchor: "x", scaleratio: 1 },
    legend: { orientation: "h", y: -0.08 },
    uirevision: "map",  // a zoom or pan by the user is kept across updates
    hovermode: "closest",
  };
  if (dash.map) {
    layout.xaxis.range = dash.map.extent.slice(0, 2);
    layout.yaxis.range = dash.map.extent.slice(2, 4);
  }
  Plotly.react("map", [mapTrace(), ...robots.flatMap(robotTraces)], layout, { displaylogo: false });
}

async function onMapClick(event) {
  const point = event.points.find((p) => p.curveNumber === 0) || event.points[0];
  if (!dash.config.allow_goals) { say("goals from the map are off (--allow-goals)"); return; }
  if (!dash.selected) { say("select a robot first (click its row)"); return; }
  const goal = { robot_id: dash.selected, x: point.x, y: point.y };
  say(`sending ${goal.robot_id} to (${goal.x.toFixed(2)}, ${goal.y.toFixed(2)})...`);
  const reply = await fetch("/api/goal", {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(goal),
  });
  if (reply.ok) {
    const sent = await reply.json();
    say(`goal ${sent.goal_id} sent to ${sent.robot_id}: (${goal.x.toFixed(2)}, ${goal.y.toFixed(2)})`);
  } else {
    say(`goal refused: ${await reply.text()}`);
  }
}

// --- tables and charts -------------------------------------------------------------------

const fmt = (v, digits = 2) => (v === null || v === undefined ? "-" : Number(v).toFixed(digits));
const ms = (seconds) => (seconds === null || seconds === undefined ? "-" : (1000 * seconds).toFixed(0));

function sparkline(points) {
  if (points.length < 2) return "";
  const values = points.map((p) => p[1]);
  const top = Math.max(BUDGET_MS, ...values);
  const step = 100 / (values.length - 1);
  const line = values.map((v, i) => `${(i * step).toFixed(1)},${(20 - (18 * v) / top).toFixed(1)}`).join(" ");
  const budget = (20 - (18 * BUDGET_MS) / top).toFixed(1);
  return `<svg class="spark" width="100" height="20"><line x1="0" x2="100" y1="${budget}" y2="${budget}" stroke="#e57373" stroke-dasharray="2"/><polyline fill="none" stroke="#1565c0" points="${line}"/></svg>`;
}

function events(robot, now) {
  return robot.events.slice(-2).reverse().map(([t, what]) => `${what} ${Math.max(0, now - t).toFixed(0)}s`).join(", ");
}

function cell(text, cls) {
  const td = document.createElement("td");
  if (cls) td.className = cls;
  td.textContent = text;
  return td;
}

function updateRobots() {
  const body = document.querySelector("#robots tbody");
  const now = dash.fleet.time;
  body.replaceChildren(...dash.fleet.robots.map((robot) => {
    const s = robot.status || {};
    const tr = document.createElement("tr");
    tr.dataset.robot = robot.id;
    if (robot.id === dash.selected) tr.className = "selected";
    tr.onclick = () => { dash.selected = robot.id; update(); };
    const id = cell(robot.id, "text");
    id.style.borderLeft = `6px solid ${colourOf(robot.id)}`;
    const spark = document.createElement("td");
    spark.innerHTML = sparkline(robot.round_trips_ms);
    tr.append(
      id,
      cell(s.state || "-", `text state-${s.state}`),
      cell(s.goal_outcome || "-", "text"),
      cell(robot.pose ? `${fmt(robot.pose[0])}, ${fmt(robot.pose[1])}` : "-", "pose"),
      cell(robot.goal ? `${fmt(robot.goal[0])}, ${fmt(robot.goal[1])}` : "-", "goal-at"),
      cell(fmt(s.distance_to_goal)),
      cell(ms(s.command_age)),
      cell(ms(s.round_trip_p99)),
      spark,
      cell(s.shield_interventions ?? "-"),
      cell(s.watchdog_stops ?? "-"),
      cell(s.recovery ? `${s.recoveries} (${s.recovery})` : (s.recoveries ?? "-")),
      cell(events(robot, now), "text"),
    );
    return tr;
  }));
}

function updateServices() {
  const services = dash.fleet.services;
  const body = document.querySelector("#services tbody");
  body.replaceChildren(...services.map((sv) => {
    const tr = document.createElement("tr");
    const admitted = sv.admitted === null ? "-" : `${sv.admitted}/${sv.capacity ?? "-"}`;
    tr.append(cell(sv.key, "text"), cell(sv.serving ? "yes" : "NO"), cell(sv.robots), cell(admitted),
              cell(fmt(sv.cost_ms, 1)), cell(sv.processed), cell(sv.rejected), cell(sv.refused),
              cell(sv.dropped));
    return tr;
  }));
  Plotly.react("load", [
    { type: "bar", name: "robots", offsetgroup: "robots", x: services.map((s) => s.key), y: services.map((s) => s.robots) },
    { type: "bar", name: "tick ms", offsetgroup: "tick", x: services.map((s) => s.key), y: services.map((s) => s.cost_ms ?? 0), yaxis: "y2" },
  ], {
    margin: { l: 40, r: 40, t: 10, b: 40 }, barmode: "group", uirevision: "load",
    yaxis: { title: "robots" }, yaxis2: { title: "tick ms", overlaying: "y", side: "right" },
    legend: { orientation: "h", y: 1.15 },
  }, { displaylogo: false });
}

function updateLatency() {
  const traces = dash.fleet.robots.map((r) => ({
    type: "scatter", mode: "lines", name: r.id, line: { color: colourOf(r.id) },
    x: r.round_trips_ms.map((p) => new Date(p[0] * 1000)), y: r.round_trips_ms.map((p) => p[1]),
  }));
  Plotly.react("latency", traces, {
    margin: { l: 40, r: 10, t: 10, b: 30 }, uirevision: "latency", yaxis: { rangemode: "tozero" },
    shapes: [{ type: "line", xref: "paper", x0: 0, x1: 1, y0: BUDGET_MS, y1: BUDGET_MS, line: { color: "#e57373", dash: "dash" } }],
    legend: { orientation: "h", y: 1.15 },
  }, { displaylogo: false });
}

function update() {
  if (!dash.fleet) return;
  const ids = dash.fleet.robots.map((r) => r.id);
  if (!ids.includes(dash.selected)) dash.selected = ids.length ? ids[0] : null;
  updateRobots();
  updateServices();
  updateLatency();
  drawMap();
}

start();
