// What the cell page and the factory view share: following a cell's stream and merging
// its deltas into one view object (the same shape as the server's snapshot).
"use strict";

const STATE_COLOURS = {
  idle: "#6b7280", busy: "#2563eb", unreachable: "#f59e0b", lost: "#dc2626",
  failing: "#db2777", "held out": "#9d174d", "out of service": "#111827", unknown: "#b8bec9",
};
const RESULT_CLASS = { running: "running", succeeded: "ok", failed: "failed" };

// A delta changes only what it names: dicts merge by key, lists append, the rest replaces.
const MERGED = ["agents", "plans", "actions", "replans"];
const APPENDED = { events: 200 };

function mergeDelta(view, delta) {
  for (const [key, value] of Object.entries(delta)) {
    if (MERGED.includes(key)) {
      view[key] = view[key] || {};
      for (const [id, item] of Object.entries(value)) view[key][id] = item;
    } else if (key in APPENDED) {
      view[key] = (view[key] || []).concat(value).slice(-APPENDED[key]);
    } else {
      view[key] = value;
    }
  }
  return view;
}

// Follow one cell: onView(view, delta|null) after the snapshot and after every delta;
// onLink(ok) when the stream to the dashboard server is up or down.
function followCell(cell, onView, onLink) {
  const source = new EventSource(`/api/cell/${encodeURIComponent(cell)}/stream`);
  let view = null;
  source.addEventListener("snapshot", (e) => {
    view = JSON.parse(e.data);
    view.clockOffset = view.now - Date.now() / 1000;
    onLink(true);
    onView(view, null);
  });
  source.addEventListener("delta", (e) => {
    if (!view) return;
    const delta = JSON.parse(e.data);
    if (delta.snapshot) { // another run began: its view comes whole, nothing of the last kept
      view = { ...delta.snapshot, controls: view.controls };
      view.clockOffset = delta.now - Date.now() / 1000;
      onView(view, null);
      return;
    }
    mergeDelta(view, delta);
    view.clockOffset = delta.now - Date.now() / 1000;
    onView(view, delta);
  });
  source.onerror = () => onLink(false);
  return source;
}

// The server's clock now, in seconds (heartbeat ages are counted on it).
function serverNow(view) {
  return Date.now() / 1000 + (view.clockOffset || 0);
}

// When the daemon left the bus (gone, or exited after the run), else null: from then on
// nothing runs, and what stopped with it is aged at that moment (as the server does).
function daemonLeft(view) {
  return ["gone", "exited"].includes(view.daemon.status) ? view.daemon.since : null;
}

function clock(stamp) {
  if (stamp == null) return "";
  return new Date(stamp * 1000).toLocaleTimeString([], { hour12: false });
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (v !== null && v !== undefined && v !== false) node.setAttribute(k, v);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

function statePill(state) {
  return el("span", { class: "pill", style: `background:${STATE_COLOURS[state] || "#999"}` },
            state);
}

function daemonBanner(view, linked) {
  if (!linked) return { cls: "gone", text: "No connection to the dashboard server: retrying." };
  const d = view.daemon;
  const since = ` (since ${clock(d.since)})`;
  switch (d.status) {
    case "running": return { cls: "running", text: `Daemon running${d.host ? ` on ${d.host}, pid ${d.pid}` : ""}` };
    case "gone": return { cls: "gone", text: `DAEMON GONE${since}: ${d.detail}` };
    case "not answering": return { cls: "warn", text: `DAEMON NOT ANSWERING${since}: ${d.detail}` };
    case "finished": case "exited": // a run that ended well says so calmly
      return { cls: view.run?.finished?.goal_reached === false ? "warn" : "finished",
               text: `${d.detail}${since}` };
    default: return { cls: "waiting", text: `Waiting for the daemon: ${d.detail}` };
  }
}

function fmt(x) { return typeof x === "number" ? x.toFixed(3) : "?"; }

// One line for a journal event, as the page lists it.
function eventText(e) {
  const d = e.data || {};
  switch (e.kind) {
    case "dispatch": return `→ ${d.what}`;
    case "done": return `${d.result === "succeeded" ? "✓" : "✗"} ${d.what}${d.reason ? ` (${d.reason})` : ""}`;
    case "replan": return `replan (${d.trigger}): ${d.detail || ""} → ${d.outcome}${d.reason ? `: ${d.reason}` : ""}`;
    case "control": return `control ${d.command}${d.target ? ` ${d.target}` : ""}: ${d.applied === false ? `REFUSED: ${d.reason}` : "applied"}`;
    case "lost": case "unreachable": return `${d.agent} ${e.kind} (no heartbeat for ${d.silent_s} s)`;
    case "back": case "reachable": case "restarted": return `${d.agent} ${e.kind}`;
    case "failing": return `${d.agent} keeps failing: ${d.cause}`;
    case "finished": return `finished: ${d.reason}`;
    case "plan": return `plan v${d.plan_version} (${d.trigger}): ${d.steps} steps, cost ${fmt(d.cost)}, `
      + (d.proven ? "proven optimal" : `not proven (bound ${fmt(d.lower_bound)})`);
    case "paused": return `paused by ${d.by || "?"}${d.reason ? `: ${d.reason}` : ""} (${d.in_flight ?? 0} in flight finish)`;
    case "resumed": return `resumed by ${d.by || "?"}${d.reason ? `: ${d.reason}` : ""}`;
    case "agent_out": return `${d.agent} out of service${d.reason ? `: ${d.reason}` : ""}`;
    case "agent_in": return `${d.agent} back in service`;
    case "late": return `${d.what} succeeded after its timeout (${d.applied ? "applied" : `not applied: ${d.reason}`})`;
    case "holding": return `holding: no plan without ${Object.keys(d.missing || {}).join(", ")}`;
    case "journal_held": return `HOLD: journal cannot be written: ${d.error}`;
    case "journal_ok": return `journal writable again after ${d.held_s} s`;
    case "rejected": return `${d.security ? "SECURITY " : ""}refused ${d.type || "message"} ${d.key || d.agent || ""}: ${d.reason}`;
    default: return `${e.kind} ${JSON.stringify(d)}`;
  }
}
