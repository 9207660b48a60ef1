// The cell page: map, agents, live Gantt (planned against executed, replans marked),
// orders, replans, journal events and the controls. Fed by the cell's SSE stream.
"use strict";

const CELL = decodeURIComponent(location.pathname.split("/")[2]);
const MAP_SCALE = 420; // px per metre on the map
// "Follow now": at most the last minute and the next half, in the run's own time (a
// rehearsal at --time-scale 0.05 shows as many actions as a real run), narrowed so that
// the shortest action's bar is wide enough for its label.
const FOLLOW_NOMINAL_S = 60;
const LABEL_PX = 100; // "Follow now" is narrowed until the shortest action gets this much room
let view = null, linked = false, follow = "now";
let live = null, past = null; // the run followed now; an earlier run chosen to look at
let shownPlan = null; // the plan version whose planned bars are drawn

// -- the Gantt (vis-timeline) -----------------------------------------------------------
const items = new visTimeline.DataSet();
const groups = new visTimeline.DataSet();
const timeline = new visTimeline.Timeline(document.getElementById("gantt"), items, groups, {
  // stacked: an agent's bars never overlap in time, replan markers close together do
  stack: true, orientation: "top", showCurrentTime: true, groupOrder: "order",
  margin: { item: { horizontal: 0, vertical: 4 } }, zoomMin: 100, maxHeight: 520,
  verticalScroll: true, tooltip: { followMouse: true, overflowMethod: "cap" },
  format: { minorLabels: { second: "HH:mm:ss", millisecond: "ss.SSS" } },
});
timeline.on("rangechange", (props) => { if (props.byUser) follow = null; });

function escapeHtml(text) {
  return String(text ?? "").replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}

// A bar's label, short: the action and its object ("pick base_1", "→ workspace"); the whole
// sentence is in its tooltip. Argument positions are the action schemas' (runtime.cell.actions).
function shortLabel(step) {
  const a = step.args || [];
  switch (step.action) {
    case "pick": case "place": return `${step.action} ${a[1] ?? ""}`;
    case "assemble": return `mount ${a[1] ?? ""}`;
    case "cooperate": return `guide ${a[2] ?? ""}`;
    case "move": return `→ ${a[4] ?? "?"}`; // what it carries is in the tooltip
    default: return step.action || "?";
  }
}

function setupGroups() {
  const rows = [{ id: "__plan", content: "<b>plan</b>", order: 0, className: "plan-row" }];
  Object.keys(view.agents).forEach((agent, i) => {
    rows.push({ id: `${agent}:x`, content: `<b>${escapeHtml(agent)}</b>`, order: 2 * i + 1 });
    rows.push({ id: `${agent}:p`, content: `<span class="note">${escapeHtml(agent)} planned</span>`,
                order: 2 * i + 2, className: "planned-row" });
  });
  groups.clear();
  groups.add(rows);
}

function actionItems(action) {
  // a running bar grows until now, or until the daemon went away (nothing runs on then)
  const now = daemonLeft(view) ?? serverNow(view);
  const end = action.end ?? Math.max(now, (action.start ?? now) + 0.05);
  if (action.start == null) return [];
  const cls = RESULT_CLASS[action.result] || "other";
  const progress = action.result === "running" && action.progress != null
    ? ` ${Math.round(action.progress * 100)}%` : "";
  const title = `${escapeHtml(action.what || action.id)}<br>${escapeHtml(action.id)}: ${escapeHtml(action.result)}`
    + (action.reason ? `<br>${escapeHtml(action.reason)}` : "")
    + `<br>${clock(action.start)} – ${action.end ? clock(action.end) : "now"}`;
  return (action.agents || []).map((agent) => ({
    id: `x:${action.id}:${agent}`, group: `${agent}:x`, start: action.start * 1000,
    end: end * 1000, content: escapeHtml(shortLabel(action)) + progress, title,
    className: `exec ${cls}`,
  }));
}

function planItems(plan) {
  const scale = view.scale || 1, at = plan.stamp || serverNow(view);
  const out = [];
  for (const step of plan.steps || []) {
    const title = `plan v${plan.version} step ${step.index}: ${escapeHtml(step.action)} `
      + `${escapeHtml((step.args || []).join(" "))}<br>cost ${step.cost?.toFixed?.(3) ?? "?"}`
      + (step.after?.length ? `<br>after steps ${step.after.join(", ")}` : "");
    for (const agent of step.agents || []) {
      out.push({ id: `p:${plan.version}:${step.index}:${agent}`, group: `${agent}:p`,
                 start: (at + step.start * scale) * 1000, end: (at + step.end * scale) * 1000,
                 content: escapeHtml(shortLabel(step)), title, className: "planned" });
    }
  }
  return out;
}

function replanItem(r, i) {
  const cost = r.cost_before != null || r.cost_after != null
    ? `<br>cost ${fmt(r.cost_before)} → ${fmt(r.cost_after)}` : "";
  const proof = r.proven != null ? `<br>${r.proven ? "proven optimal" : `not proven; bound ${fmt(r.lower_bound)}`}` : "";
  return {
    id: `r:${i}`, group: "__plan", start: r.stamp * 1000, type: "box", className: "replan",
    content: `${r.to_version ? `v${r.to_version}` : escapeHtml(r.outcome || "?")}: ${escapeHtml(r.trigger)}`,
    title: `replan (${escapeHtml(r.trigger)}): ${escapeHtml(r.detail || "")}<br>${escapeHtml(r.outcome || "")} `
      + `${escapeHtml(r.reason || "")}${cost}${proof}${r.seconds != null ? `<br>planned in ${r.seconds} s` : ""}`,
  };
}


function updateGantt(delta) {
  const changed = delta ? Object.values(delta.actions || {}) : Object.values(view.actions);
  const running = Object.values(view.actions).filter((a) => a.result === "running");
  items.update([...changed, ...running].flatMap(actionItems));
  const current = Math.max(0, ...Object.keys(view.plans).map(Number));
  const replot = !delta || delta.plans || delta.scale !== undefined;
  if (current && (current !== shownPlan || replot)) {
    items.remove(items.getIds({ filter: (it) => it.className === "planned" }));
    items.add(planItems(view.plans[String(current)]));
    shownPlan = current;
  }
  const first = view.plans["1"];
  if (first?.stamp && (!delta || delta.plans?.["1"])) {
    items.update([{ id: "r:start", group: "__plan", type: "box", className: "start",
                    start: first.stamp * 1000, content: "v1: start" }]);
  }
  const markers = delta ? delta.replans || {} : view.replans;
  items.update(Object.entries(markers).map(([i, r]) => replanItem(r, i)));
  document.getElementById("plan-label").textContent = current
    ? `plan v${current}, cost ${fmt(view.plans[String(current)].cost)}; planned bars at ×${view.scale}`
    : "no plan yet";
  moveWindow();
}

// The action that ended last, and "now" for the window: the clock while the run goes on,
// the end of its last action once it is over (a short run that ended must not leave an
// empty window; the moment its daemon said so may come well after, on a loaded machine).
const endOf = (a) => a.end ?? a.start ?? 0;

function lastAction() {
  let last = null;
  for (const a of Object.values(view.actions)) if (!last || endOf(a) > endOf(last)) last = a;
  return last;
}

function overAt() { return view.run.finished?.at ?? daemonLeft(view); } // null: going on

function followedNow() {
  const over = overAt();
  if (over == null) return serverNow(view);
  const last = lastAction();
  return last ? endOf(last) : over;
}

// The span "Follow now" keeps in view, in nominal seconds: a minute, or less when the
// Gantt is narrow, so that the shortest action's bar still has room for its label.
function followSpan() {
  const shortest = Math.min(...Object.values(view.layout.durations).filter((d) => d > 0), 60);
  const width = document.querySelector("#gantt .vis-panel.vis-center")?.clientWidth || 600;
  return Math.min(FOLLOW_NOMINAL_S, (width / LABEL_PX) * shortest / 1.5); // window: 1.5 spans
}

function moveWindow() {
  if (follow === "fit") timeline.fit({ animation: false });
  else if (follow === "now") {
    const now = followedNow() * 1000;
    let span = followSpan() * (view.scale || 1) * 1000;
    const last = overAt() != null ? lastAction() : null;
    if (last?.start != null) span = Math.max(span, (now - last.start * 1000) * 1.1); // whole
    timeline.setWindow(now - span, now + span / 2, { animation: false });
  }
}

document.getElementById("view-fit").onclick = () => { follow = "fit"; moveWindow(); };
document.getElementById("view-follow").onclick = () => { follow = "now"; moveWindow(); };
document.getElementById("view-in").onclick = () => { follow = null; timeline.zoomIn(0.5, { animation: false }); };
document.getElementById("view-out").onclick = () => { follow = null; timeline.zoomOut(0.5, { animation: false }); };

// -- the map (vis-network, fixed positions in metres) ------------------------------------
const mapNodes = new vis.DataSet(), mapEdges = new vis.DataSet();
let network = null;

function xy(p) { return { x: p[0] * MAP_SCALE, y: -p[1] * MAP_SCALE }; }

function setupMap() {
  const L = view.layout, nodes = [], edges = [];
  for (const [robot, r] of Object.entries(L.robots)) {
    if (!isFinite(r.reach)) continue;
    nodes.push({ id: `range:${robot}`, ...xy(r.base), shape: "dot", size: r.reach * MAP_SCALE,
                 color: { background: "rgba(37,99,235,0.05)", border: "rgba(37,99,235,0.45)" },
                 shapeProperties: { borderDashes: [6, 6] }, chosen: false });
    nodes.push({ id: `base:${robot}`, ...xy(r.base), shape: "triangle", size: 14,
                 color: "#9ca3af", label: `${robot} base\nrange ${r.reach} m`,
                 font: { size: 20, color: "#6b7280" } });
  }
  for (const [name, p] of Object.entries(L.paths)) {
    const pts = p.points;
    pts.forEach((q, i) => {
      if (i > 0 && i < pts.length - 1) nodes.push({ id: `wp:${name}:${i}`, ...xy(q), shape: "dot",
                                                     size: 2, color: "#9ca3af" });
    });
    const ids = [`loc:${p.ends[0]}`, ...pts.slice(1, -1).map((_, i) => `wp:${name}:${i + 1}`), `loc:${p.ends[1]}`];
    for (let i = 1; i < ids.length; i++) {
      edges.push({ id: `${name}:${i}`, from: ids[i - 1], to: ids[i], color: "#6b7280", width: 3,
                   label: i === Math.ceil((ids.length - 1) / 2) ? name : undefined,
                   font: { size: 20, color: "#4b5563", strokeWidth: 4 } });
    }
  }
  for (const [name, p] of Object.entries(L.locations)) {
    nodes.push({ id: `loc:${name}`, ...xy(p), shape: "box", label: name,
                 color: { background: "#f3f4f6", border: "#374151" }, font: { size: 26 },
                 margin: 8 });
  }
  mapNodes.clear(); mapEdges.clear();
  mapNodes.add(nodes); mapEdges.add(edges);
  mapNodes.add(agentNodes());
  network = new vis.Network(document.getElementById("map"), { nodes: mapNodes, edges: mapEdges }, {
    physics: false, interaction: { dragNodes: false, hover: true, selectable: false },
    edges: { smooth: false }, nodes: { fixed: true },
  });
  network.once("afterDrawing", () => network.fit({ animation: false }));
}

function agentNodes() {
  const L = view.layout, byPlace = {};
  return Object.values(view.agents).map((a) => {
    const at = L.locations[a.location] || L.robots[a.name]?.base || [0, 0, 0];
    const k = (byPlace[a.location] = (byPlace[a.location] ?? -1) + 1);
    const p = xy(at);
    const label = `${a.name}\n${a.state}${a.holding ? `\n${a.holding}` : ""}`;
    // beside its place, agents at one place side by side
    return { id: `agent:${a.name}`, x: p.x - 60 + 95 * k, y: p.y + 62, shape: "dot", size: 20,
             label, color: { background: STATE_COLOURS[a.state] || "#999", border: "#111" },
             font: { size: 22, strokeWidth: 4 }, borderWidth: a.out_of_service ? 5 : 2,
             shapeProperties: { borderDashes: a.out_of_service ? [3, 3] : false } };
  });
}

// -- tables -------------------------------------------------------------------------
function renderSummary() {
  const r = view.run;
  const card = (label, value, id) => el("div", { class: "card", id }, el("span", { class: "label" }, label),
                                        el("span", { class: "value" }, value));
  const box = document.getElementById("summary");
  box.replaceChildren(
    card("run", r.run_id || "–", "run-id"),
    card("plan version", r.plan_version ? `v${r.plan_version}` : "–", "plan-version"),
    card("actions done", `${r.done}/${r.total}`, "actions-done"),
    card("parts done", `${r.parts_done}/${r.parts_total}`, "parts-done"),
    card("cycle time", r.cycle_time != null ? `${r.cycle_time.toFixed(2)} s` : "–", "cycle-time"),
    card("cost so far", (r.cost_so_far ?? 0).toFixed(3), "cost"),
    card("run state", r.finished ? "finished" : view.daemon.status === "gone" ? "no daemon"
         : view.daemon.status === "waiting" ? "–" : r.paused ? "PAUSED" : r.no_plan ? "no plan"
         : r.planning ? "planning…" : "running", "run-state"),
  );
  if (r.no_plan) box.append(el("div", { class: "card wide warn" }, `no plan: ${r.no_plan}`));
  if (r.held) box.append(el("div", { class: "card wide warn" }, `journal held: ${r.held}`));
}

function renderAgents() {
  const now = serverNow(view);
  const rows = Object.values(view.agents).map((a) => {
    const age = heartbeatAge(a, now);
    const progress = a.progress != null
      ? el("progress", { max: 1, value: a.progress, title: `${Math.round(a.progress * 100)}%` }) : "";
    const out = a.out_of_service;
    return el("tr", { "data-agent": a.name },
      el("td", {}, el("b", {}, a.name), el("div", { class: "note" }, a.kind)),
      el("td", { class: "state" }, statePill(a.state),
         ...(a.bans || []).map((b) => el("div", { class: "note ban" },
           `banned: ${b.action} at ${b.place} (${b.reason}) ${b.until_text} `,
           el("button", { class: "small", "data-control": "unban",
                          onclick: () => control("unban", { target: `${b.agent}:${b.action}:${b.place}` }) },
              "Unban")))),
      el("td", { class: "action" }, a.what || ""),
      el("td", {}, progress),
      el("td", { class: "age" }, ageText(age)),
      el("td", {}, a.location || "", a.holding ? el("div", { class: "note" }, `holds ${a.holding}`) : ""),
      el("td", {}, el("button", { class: "small", "data-control": out ? "agent_in" : "agent_out",
                                  onclick: () => control(out ? "agent_in" : "agent_out", { target: a.name }) },
                       out ? "Back in" : "Take out")),
    );
  });
  document.querySelector("#agents tbody").replaceChildren(...rows);
}

// Heard here, or else as the daemon last said (a peer bus may not carry agents' beats here).
// Once the daemon has left, beats that stopped with it are aged at its leaving.
function heartbeatAge(a, now) {
  const left = daemonLeft(view);
  if (a.beat_at != null) return Math.max(0, (left != null && a.beat_at <= left ? left : now) - a.beat_at);
  return a.daemon_heartbeat_age ?? null;
}

function ageText(age) { return age != null ? `${age.toFixed(1)} s` : "never"; }

function updateAges() {
  const now = serverNow(view);
  for (const a of Object.values(view.agents)) {
    const cell = document.querySelector(`#agents tr[data-agent="${CSS.escape(a.name)}"] td.age`);
    if (!cell) continue;
    const age = heartbeatAge(a, now);
    cell.textContent = ageText(age);
    cell.classList.toggle("stale", age != null && age > view.layout.heartbeat_timeout
                          && daemonLeft(view) == null);
  }
}

function renderOrders() {
  const rows = (view.orders || []).map((o) => {
    const goal = (o.goal || []).map((g) => `${g.count ?? 1} ${g.kind} at ${g.at}`).join(", ");
    const id = o.id ?? o.order_id;
    const kept = o.units != null ? o.units - (o.removed || 0) : null;
    const open = !["done", "removed"].includes(o.state);
    return el("tr", { "data-order": id ?? "" }, el("td", {}, id ?? ""), el("td", {}, goal || JSON.stringify(o)),
      el("td", { class: "order-state" }, `${o.state || ""}${kept ? ` ${o.achieved ?? 0}/${kept}` : ""}`),
      el("td", {}, id != null && open ? el("button", { class: "small", onclick: () => control("order_remove", { target: String(id) }) }, "Remove") : ""));
  });
  if (!rows.length) {
    const count = {};
    for (const [kind, at] of view.run.goal || []) count[`${kind} at ${at}`] = (count[`${kind} at ${at}`] || 0) + 1;
    for (const [g, n] of Object.entries(count)) rows.push(el("tr", {}, el("td", {}, "goal"), el("td", {}, `${n} ${g}`), el("td"), el("td")));
  }
  document.querySelector("#orders tbody").replaceChildren(...rows);
}

function renderReplans() {
  const rows = Object.entries(view.replans).sort((a, b) => b[0] - a[0]).map(([, r]) => el("tr", {},
    el("td", {}, clock(r.stamp)),
    el("td", {}, r.to_version ? `v${r.from_version} → v${r.to_version}` : `v${r.from_version} (${r.outcome || "?"})`),
    el("td", {}, r.trigger), el("td", { class: "detail" }, r.detail || "", r.reason ? el("div", { class: "note" }, r.reason) : ""),
    el("td", {}, r.cost_before != null || r.cost_after != null ? `${fmt(r.cost_before)} → ${fmt(r.cost_after)}` : ""),
    el("td", {}, r.proven == null ? "" : r.proven ? "proven" : `bound ${fmt(r.lower_bound)}`)));
  document.querySelector("#replans tbody").replaceChildren(...rows);
}


function renderEvents(delta) {
  const list = document.getElementById("events");
  const fresh = delta ? delta.events || [] : view.events;
  for (const e of fresh) {
    list.prepend(el("li", { class: `ev-${e.kind}` }, el("span", { class: "time" }, clock(e.stamp)),
                    el("span", { class: "ver" }, e.version ? `v${e.version}` : ""), eventText(e)));
  }
  while (list.children.length > 60) list.lastChild.remove();
}

function renderDaemon() {
  if (!view) return;
  const b = daemonBanner(view, linked);
  const node = document.getElementById("daemon");
  node.className = `banner ${b.cls}${view.past ? " past" : ""}`;
  node.dataset.status = view.past ? "past" : linked ? view.daemon.status : "disconnected";
  node.textContent = view.past ? `Earlier run ${view.run.run_id}, read-only: ${view.daemon.detail}`
    : b.text;
  const off = view.past || !view?.controls || !linked
    || !["running", "not answering"].includes(view.daemon.status);
  document.querySelectorAll("#controls button, #agents button").forEach((btn) => { btn.disabled = off; });
}

// -- controls -----------------------------------------------------------------------
async function control(command, extra = {}) {
  const status = document.getElementById("control-status");
  if (command === "cancel" && !confirm("Cancel the run? Actions in flight finish, nothing new starts.")) return;
  status.textContent = `sending ${command}…`;
  try {
    const reply = await fetch(`/api/cell/${encodeURIComponent(CELL)}/control`, {
      method: "POST", headers: { "Content-Type": "application/json", ...csrfHeaders() },
      body: JSON.stringify({ command, ...extra }),
    });
    const body = await reply.json();
    status.textContent = reply.ok ? `${command} sent; the daemon's answer shows in the events` : `${command}: ${body.error}`;
  } catch (err) {
    status.textContent = `${command}: ${err}`;
  }
}

for (const id of ["pause", "resume", "cancel"]) {
  document.getElementById(id).onclick = () => control(id);
}
document.getElementById("order-add").onclick = () => control("order_add", { goal: [{
  kind: document.getElementById("order-kind").value, at: document.getElementById("order-at").value,
  count: Number(document.getElementById("order-count").value) || 1 }] });

let orderFormSet = false; // set from the run's goal once, then left to the operator
function setupOrderForm() {
  const options = (names) => names.map((n) => el("option", { value: n }, n));
  document.getElementById("order-kind").replaceChildren(...options(view.layout.kinds));
  document.getElementById("order-at").replaceChildren(...options(Object.keys(view.layout.locations)));
  presetOrderForm();
}

function presetOrderForm() {
  const goal = view.run.goal?.[0];
  if (!goal || orderFormSet) return;
  document.getElementById("order-kind").value = goal[0];
  document.getElementById("order-at").value = goal[1];
  orderFormSet = true;
}

// -- earlier runs: kept by the server, shown read-only ----------------------------------
function renderRuns() {
  const runs = live?.history || [];
  const choice = document.getElementById("run-choice");
  const label = (r) => `${r.run_id}: ${r.outcome}, ${r.parts} parts, ended ${clock(r.ended)}`;
  choice.replaceChildren(el("option", { value: "" }, `this run${live?.run.run_id ? ` (${live.run.run_id})` : ""}, live`),
                         ...runs.map((r) => el("option", { value: r.run_id }, label(r))));
  choice.value = past ? past.run.run_id : "";
  document.getElementById("runs").hidden = !runs.length && !past;
}

document.getElementById("run-choice").onchange = async (e) => {
  const id = e.target.value;
  if (!id) { past = null; view = live; follow = "now"; render(null); return; }
  const reply = await fetch(`/api/cell/${encodeURIComponent(CELL)}/runs/${encodeURIComponent(id)}`);
  if (!reply.ok) { document.getElementById("control-status").textContent = (await reply.json()).error; return; }
  past = await reply.json();
  past.clockOffset = live.clockOffset;
  view = past; follow = "fit";
  render(null);
};

// -- wiring -------------------------------------------------------------------------
document.getElementById("cell-name").textContent = CELL;
document.title = `shopfloor ${CELL}`;

function render(delta) {
  if (!delta) {
    items.clear(); shownPlan = null;
    document.getElementById("events").replaceChildren();
    setupGroups(); setupMap(); setupOrderForm();
  } else if (delta.agents || delta.run) {
    mapNodes.update(agentNodes());
    presetOrderForm();
  }
  renderSummary(); renderRuns();
  if (!delta || delta.agents) renderAgents();
  renderDaemon();  // after the agents' rows, so their Take out buttons follow the controls
  updateAges(); renderOrders(); renderReplans();
  renderEvents(delta); updateGantt(delta);
}

// Deltas are merged into the view as they come and drawn once per frame: a burst of bus
// events costs one redraw, so the page keeps up however fast the cell runs.
let pending = null;
followCell(CELL, (v, delta) => {
  live = v;
  if (past) { if (!delta) renderRuns(); return; } // looking at an earlier run: it stays put
  view = v;
  if (!delta) { pending = null; render(null); return; }
  if (pending) { mergeDelta(pending, delta); return; }
  pending = mergeDelta({}, delta);
  requestAnimationFrame(() => { const all = pending; pending = null; if (all) render(all); });
}, (ok) => { linked = ok; if (view) renderDaemon(); });

// A tablet turned, a window resized: the map fits itself again, the Gantt's window too.
window.addEventListener("resize", () => {
  if (!view) return;
  network?.fit({ animation: false });
  moveWindow();
});

// Running bars grow and heartbeat ages count up between deltas.
setInterval(() => {
  if (!view || !linked || past) return;
  updateAges();
  const running = Object.values(view.actions).filter((a) => a.result === "running");
  if (running.length) items.update(running.flatMap(actionItems));
  if (follow === "now") moveWindow();
}, 500);
